# The paper's "Canonical MLP": the MLP (256-256-128-128 LeakyReLU + LSTM 128) trained on the canonical body
# only, evaluated on the paper dataset (zero-shot on every bipedal variant; all of them have the canonical
# body's 43 observations and 4 motors). Trained with this project's PPO recipe of canonical-mlp.yaml.
env:
  bodies: bipedal
  num_envs: 32
model:
  name: mlp
  hidden: [256, 256, 128, 128]
  lstm: 128
  init_log_std: -0.5
algo:
  name: ppo
  fragment_length: 256
  gamma: 0.99
  gae_lambda: 0.95
  lr: 3.0e-4
  lr_schedule: linear
  epochs: 10
  minibatches: 4
  clip: 0.2
eval:
  bodies: paper-bipedal:test
  episodes: 10
  every: 100
train:
  total_steps: 10000000
  checkpoint_every: 50
  threads: 2
tracking:
  experiment: canonical-only-mlp
