# The whole distributed job in miniature: rollout actors, learning, checkpoints, validation on the
# validation bodies, the champion alias, and the final multitask / zero-shot table. Under 3 minutes on
# 2 cores (Ray start-up included):  jsonwalker train --config configs/smoke.yaml
env:
  bodies: paper-bipedal:train      # 60 train bodies; validation and test bodies: the dataset's other splits
  num_envs: 8
  max_episode_steps: 200
model:
  name: mlp
  hidden: [64, 64]
  lstm: 32
algo:
  fragment_length: 64              # 2 workers x 8 envs x 64 steps = 1024 samples per update
  epochs: 2
  minibatches: 2
train:
  total_steps: 12288               # 12 updates
  checkpoint_every: 4              # checkpoints at 4096, 8192, 12288 env steps
  threads: 1
tracking:
  experiment: smoke
service:
  rollout_workers: 2
  rollout_cpus: 0.5                # fits a 2-core machine: 2 x 0.5 + learner 0.5 + validation 0.5
  learner_cpus: 0.5
  validation_workers: 1
  validation_cpus: 0.5
  valid_episodes: 2                # 30 validation bodies x 2 episodes per checkpoint (default 100)
  final_episodes: 2                # the champion on 60 train + 30 test bodies
