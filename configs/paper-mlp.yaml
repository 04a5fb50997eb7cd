# The paper's MLP baseline on the paper dataset: per frame 256-256-128-128 LeakyReLU, LSTM cell 128 (late
# fusion), trained with the paper's A2C settings (Table 3 and its code): 20-step rollouts, gamma 0.99,
# GAE tau 1.0, Adam with AMSGrad, eps 1e-3, entropy 0.01, value weight 0.5, rewards clipped to [-1, 1].
# lr: one point of the paper's grid {1e-4, 5e-4, 2.5e-4, 1e-3, 5e-5, 2.5e-5, 1e-5} (sweep with --set algo.lr=...).
env:
  bodies: paper-bipedal:train
  num_envs: 16
model:
  name: mlp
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
  experiment: paper-mlp
