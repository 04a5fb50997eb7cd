# Table 1, beyond the paper: a limb-token transformer (learner.transformer): one token per body part (with the
# joint that moves it) and a hull token with the lidar (obs_mode tokens, bodies.tokens), 2 pre-norm
# self-attention blocks of width 64 (2 heads, feed-forward 128), an LSTM of 64 on the hull token, the action
# mean and the value read from the motors' tokens; 103,314 parameters. The Table 1 recipe of
# configs/table1/mlp.yaml (same algorithm, same env-step budget, same samples per update); its step size is
# the MLP's, which a study on the 12M schedule kept against 1e-3 (results/table1/studies/transformer-lr). Speed on 2 cores shared with other jobs (load average 4-12,
# so rough): benchmarks/learner_speed.py --presets table1/mlp table1/convlstm table1/transformer --threads 1
# --rounds 2, learner samples/s 595 / 210 / 411, serial env steps/s 361 / 148 / 269; a 2-minute --serial run
# of this preset 270-390 env steps/s an update (learner 450-630 samples/s). One command:
#   jsonwalker train --config configs/table1/transformer.yaml
env:
  bodies: paper-bipedal:train
  obs_mode: tokens
  num_envs: 16                     # per rollout actor
model:
  name: transformer
  d_model: 64
  layers: 2
  heads: 2
  ff: 128
  lstm: 64
  init_log_std: -0.5
algo:
  name: ppo
  fragment_length: 256
  gamma: 0.99
  gae_lambda: 0.95
  lr: 3.0e-4                       # ahead of 1e-3 on the 12M schedule (results/table1/studies/transformer-lr)
  lr_schedule: linear
  epochs: 10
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
  threads: 1                       # the learner's torch threads, as the MLP rows
tracking:
  experiment: table1
  run_name: table1-transformer
  register_as: table1-transformer
service:
  rollout_workers: 2
  rollout_cpus: 0.5
  learner_cpus: 0.5
  validation_workers: 1
  validation_cpus: 0.5
  max_policy_lag: 2
  valid_episodes: 5                # x 30 validation bodies per checkpoint
  final_episodes: 100              # the champion on each of the 60 train and 30 test bodies (the paper)
