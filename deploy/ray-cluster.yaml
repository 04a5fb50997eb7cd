# `ray up` example: a Ray cluster on machines you already have (the on-prem "local" provider), every node
# running the jsonwalker image. For a cloud, swap `provider` (aws / gcp / azure: see Ray's cluster
# launcher docs) and keep the rest.
#
#   ray up deploy/ray-cluster.yaml                  # starts the head and the workers
#   ray exec deploy/ray-cluster.yaml 'mlflow server --backend-store-uri sqlite:////data/mlflow.db \
#       --artifacts-destination /data/artifacts --host 0.0.0.0 --port 5000' --tmux   # MLflow beside Ray
#   ray dashboard deploy/ray-cluster.yaml           # forwards the dashboard to 127.0.0.1:8265
#   ray job submit --address http://127.0.0.1:8265 --working-dir . \
#       --runtime-env-json '{"env_vars": {"MLFLOW_TRACKING_URI": "http://HEAD_IP:5000"}}' \
#       -- jsonwalker train --config configs/paper-mlp.yaml
#   ray down deploy/ray-cluster.yaml
cluster_name: jsonwalker

provider:
  type: local
  head_ip: 10.0.0.10                 # replace: the head machine
  worker_ips: [10.0.0.11, 10.0.0.12] # replace: CPU machines, and one with a GPU for the learner

auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519

docker:
  image: jsonwalker:0.1.0            # deploy/Dockerfile; the GPU node: jsonwalker:0.1.0-gpu
  container_name: jsonwalker
  pull_before_run: false
  run_options:
    - --ulimit nofile=65536:65536
    - -v /data:/data                 # the MLflow store on the head
  worker_run_options:
    - --gpus all                     # harmless on CPU-only nodes without the NVIDIA runtime: remove there

max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 30

head_start_ray_commands:
  - ray stop                         # inside the container: only this node's Ray
  - >-
    RAY_USAGE_STATS_ENABLED=0 ray start --head --port=6379 --dashboard-host=0.0.0.0
    --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 ray start --address=$RAY_HEAD_IP:6379
