# A CPU-sized ConvLSTM on the paper dataset: three ConvLSTM layers 8-16-16 (about 46k parameters, ~25 MMAC
# per step); otherwise as paper-convlstm.yaml: first kernel 4, then 3, padding 1 (24 x 24 -> 23 x 23), 3x3
# heads for the value, mean and std grids, the paper's A2C settings. Sized for a 2-core machine (8 envs).
env:
  bodies: paper-bipedal:train
  num_envs: 8
  obs_mode: grid
model:
  name: convlstm
  channels: [8, 16, 16]
  first_kernel: 4
  kernel: 3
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
  device: cpu
  threads: 2
tracking:
  experiment: paper-convlstm-cpu
