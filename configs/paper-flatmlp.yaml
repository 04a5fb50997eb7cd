# The paper's FlatMLP on the paper dataset: the MLP of paper-mlp.yaml on [flat state, flattened occupancy
# channels of the 24 x 24 body grid] (env.obs_mode: flat+grid), with the paper's A2C settings (see
# paper-mlp.yaml: 20-step rollouts, gamma 0.99, tau 1.0, Adam AMSGrad eps 1e-3, entropy 0.01, value 0.5).
env:
  bodies: paper-bipedal:train
  num_envs: 16
  obs_mode: flat+grid
model:
  name: flatmlp
  hidden: [256, 256, 128, 128]
  lstm: 128
algo:
  name: a2c
  fragment_length: 20
  gamma: 0.99
  gae_lambda: 1.0
  lr: 2.5e-4
  adam_eps: 1.0e-3
  amsgrad: true
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_advantages: false
  reward_clip: 1.0
eval:
  bodies: paper-bipedal:valid
  episodes: 10
  every: 500
train:
  total_steps: 50000000
  checkpoint_every: 500
  log_every: 10
tracking:
  experiment: paper-flatmlp
