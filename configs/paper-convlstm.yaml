# The paper's ConvLSTM (its best model) on the paper dataset, GPU-sized: four ConvLSTM layers 32-64-128-128
# (first kernel 4, then 3, padding 1: the 24 x 24 x 20 body grid -> 23 x 23 motor space), 3x3 heads for the
# value, mean and std grids (2 channels each); about 2.4M parameters and 1.2 GMAC per step. The learner
# takes CUDA when present (train.device: auto). The paper's A2C settings (see paper-mlp.yaml).
env:
  bodies: paper-bipedal:train
  num_envs: 16
  obs_mode: grid
model:
  name: convlstm
  channels: [32, 64, 128, 128]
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
  device: auto
tracking:
  experiment: paper-convlstm
