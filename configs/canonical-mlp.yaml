# The paper's MLP (256-256-128-128 LeakyReLU + LSTM 128, late fusion) trained with PPO on the canonical
# BipedalWalker body. Benchmark: benchmarks/learning_canonical.py (target: 100-episode mean >= 300).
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
  fragment_length: 256     # 32 envs x 256 steps = 8192 samples per update
  gamma: 0.99
  gae_lambda: 0.95
  lr: 3.0e-4
  lr_schedule: linear
  epochs: 10
  minibatches: 4           # 8 whole env sequences of 256 steps each
  clip: 0.2
  vf_coef: 0.5
  ent_coef: 0.0
  max_grad_norm: 0.5
eval:
  episodes: 10
  every: 50
train:
  total_steps: 10000000
  checkpoint_every: 50
  threads: 2
  sampler_workers: 2       # --serial: the 32 envs step in 2 processes (learner.sampler_pool), one per core
tracking:
  experiment: canonical-mlp
