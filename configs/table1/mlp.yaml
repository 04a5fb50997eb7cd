# Table 1, row "MLP": the paper's MLP (256-256-128-128 LeakyReLU + LSTM 128, late fusion) on the 60
# paper-bipedal train bodies, validated on the 30 valid bodies, tested zero-shot on the 30 test bodies.
# The Table 1 recipe (the same algorithm and env-step budget in all rows of configs/table1/): PPO with GAE,
# 2 rollout actors x 16 envs x 256 steps = 8192 samples per update, epochs of 4 minibatches of whole sequences
# (this row: 5; each row's preset names its own: the FlatMLP 10 until its study, the Canonical MLP and the
# Transformer 10, their 5-epoch studies fell behind; the ConvLSTM 4 of 8). One command makes the row:
#   jsonwalker train --config configs/table1/mlp.yaml
env:
  bodies: paper-bipedal:train
  num_envs: 16                     # per rollout actor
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
  epochs: 5                        # half the update, the row in 77 minutes instead of 182 and as good on two seeds
                                   # (issue 37: results/table1/studies/mlp-5-epochs*; the 10-epoch row: epochs-10/)
  minibatches: 4
  clip: 0.2
  vf_coef: 0.5
  ent_coef: 0.0
  max_grad_norm: 0.5
  reward_clip: 1.0                 # rewards clipped to [-1, 1], as the paper's A2C: results/table1/studies/mlp-reward-clip
train:
  sampler_workers: 2               # --serial only: the envs step in 2 processes (MLP preset 1.37x, ConvLSTM 1.12x
                                   # on 2 free cores: docs/performance.md); the service ignores it
  total_steps: 12000000           # the headline budget (issue 32); the first, 6M: results/table1/budget-6M
  checkpoint_every: 60             # iterations: a validated checkpoint every 491,520 env steps
  threads: 1                       # the learner's torch threads: 2 threads on 2 shared cores ran at half speed
tracking:
  experiment: table1
  run_name: table1-mlp
  register_as: table1-mlp
service:
  rollout_workers: 2
  rollout_cpus: 0.5
  learner_cpus: 0.5
  validation_workers: 1
  validation_cpus: 0.5
  max_policy_lag: 2
  valid_episodes: 5                # x 30 validation bodies per checkpoint
  final_episodes: 100              # the champion on each of the 60 train and 30 test bodies (the paper)
