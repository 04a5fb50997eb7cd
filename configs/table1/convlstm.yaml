# Table 1, row "ConvLSTM": body-space grid in, motor-space grid out (obs_mode grid, 20 channels as the
# paper), a CPU-sized ConvLSTM (8-8-8 channels, first kernel 4; the paper's 32-64-128-128 is
# configs/paper-convlstm.yaml, for a GPU). The Table 1 recipe of configs/table1/mlp.yaml (same algorithm,
# same env-step budget, same samples per update), with its step size and entropy bonus tuned for it (below)
# and the update sized for a grid model on 2 cores:
# 4 epochs of 8 minibatches (32 gradient steps per update; the MLP's 10 x 4 make 40) and truncated
# backprop through 16-step chunks whose start states are recomputed (whole 256-step sequences put a batch
# of 8 through each step: 2.2x slower). Learner speed on 2 cores, benchmarks/learner_speed.py, 12 x 12 grid:
# 8-16-16 x 10 epochs x whole sequences 51 samples/s; x bptt 16: 118; x 4 epochs: 248; 8-8-8: 465.
# One command:
#   jsonwalker train --config configs/table1/convlstm.yaml
env:
  bodies: paper-bipedal:train
  obs_mode: grid
  grid_cells: 12                   # the centre 12 x 12 of the paper's 24 x 24: every paper-bipedal body moves
                                   # inside it (its grid is the paper grid's centre, bit for bit); 2.3x the
                                   # CPU speed (learner_speed: 21 -> 49 env steps/s serial at this recipe)
  num_envs: 16                     # per rollout actor
model:
  name: convlstm
  channels: [8, 8, 8]
  first_kernel: 4
  kernel: 3
  init_log_std: -0.5
  log_std_max: -0.5                # the std grid held at or below its start (0.61): with the entropy bonus and no
                                   # bound its entropy ran from 4 to 10.6 in 885k env steps on the 60 bodies
algo:
  name: ppo
  fragment_length: 256
  gamma: 0.99
  gae_lambda: 0.95
  lr: 1.0e-3                       # on the 12M schedule (results/table1/studies/convlstm-12M-step-size): 2e-3, the
                                   # 6M row's rate (with ent_coef 0.01 and the bound above: 51.7% / 33.3% at 6M,
                                   # studies/convlstm-entropy-capped-long), collapsed after 1.5M env steps (training
                                   # return -56 -> -105 by 3M, approx KL 0.01 -> 0.04); 1e-3: +68.1 and validation
                                   # 23% solved at 3.0M; 2e-3 with target_kl 0.02: -14.1, 0%
  lr_schedule: linear
  epochs: 4
  minibatches: 8
  bptt_length: 16
  clip: 0.2
  vf_coef: 0.5
  ent_coef: 0.01                   # the paper's bonus
  max_grad_norm: 0.5
  reward_clip: 0.0                 # unclipped, unlike the other rows: clipped to [-1, 1] (the MLP's lever,
                                   # results/table1/studies/mlp-reward-clip) this recipe never took off, validation
                                   # 0% / -88.7 at 4.4M env steps against its unclipped row's 17% / 3.9 at 3.9M
                                   # (studies/convlstm-reward-clip); without the bonus (ent_coef 0) no better at
                                   # 983k (-97.0 against -93.8; studies/convlstm-clip-ent0). A fall costs 100
                                   # unclipped, 1 clipped: this network learns to stand before it walks
train:
  sampler_workers: 2               # --serial only: the envs step in 2 processes (MLP preset 1.37x, ConvLSTM 1.12x
                                   # on 2 free cores: docs/performance.md); the service ignores it
  total_steps: 12000000           # the headline budget (issue 32); the first, 6M: results/table1/budget-6M
  checkpoint_every: 60             # iterations: a validated checkpoint every 491,520 env steps
  threads: 2                       # the grid learner is the bottleneck (the actors wait on the policy lag):
                                   # service, 3.5 min: 380 env steps/s with 2 threads, 300 with 1
tracking:
  experiment: table1
  run_name: table1-convlstm
  register_as: table1-convlstm
service:
  rollout_workers: 2
  rollout_cpus: 0.5
  learner_cpus: 0.5
  validation_workers: 1
  validation_cpus: 0.5
  max_policy_lag: 2
  sample_while_learning: false     # sampling and learning alternate, as --serial: the learner gets both cores
                                   # (4-minute service runs, one after the other: 830 env steps/s against 680
                                   # with the workers sampling beside it; --serial 816); the row's run predates it
  valid_episodes: 5                # x 30 validation bodies per checkpoint
  final_episodes: 100              # the champion on each of the 60 train and 30 test bodies (the paper)
