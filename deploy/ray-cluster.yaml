# `ray up` example: a Ray cluster on AWS with three node types, every node running the jsonwalker image:
# a CPU head (the driver, MLflow), CPU workers (rollout and validation actors) and one GPU worker (the
# learner). Only the gpu type gets the CUDA image and `--gpus all`. For another cloud swap `provider` and
# the node_configs (gcp / azure: see Ray's cluster launcher docs). On machines you already have (the
# on-prem "local" provider: one node type, so one image and one set of docker options for every worker)
# list the CPU machines as worker_ips and join the GPU machine by hand, with the GPU image and the flag:
#   docker run -d --gpus all --net=host --shm-size=8g -v ~/.ray/auth_token:/home/ray/.ray/auth_token:ro \
#       ${REGISTRY}/jsonwalker:0.1.0-gpu ray start --address=HEAD_IP:6379 --num-gpus=1 --block
#   (~/.ray/auth_token: the cluster's token, `ray get-auth-token` on the head prints it)
#
# Images: set REGISTRY to the registry you pushed deploy/Dockerfile's images to, then fill it in
# (`ray up` does not expand variables; envsubst replaces only ${REGISTRY}, not $RAY_HEAD_IP below):
#   export REGISTRY=registry.example.com/ml          # replace
#   envsubst '$REGISTRY' < deploy/ray-cluster.yaml > cluster.yaml
#   ray up cluster.yaml                              # starts the head; workers come up on demand
#
# Security: whoever reaches the Ray ports (GCS 6379, raylets, workers, the Ray client port 10001) with the
# cluster's token runs code in it, and the dashboard's job API (8265) runs any command it is sent. Ray
# 2.61 authenticates them with a token by default: `ray up` ships this machine's token (~/.ray/auth_token,
# made if missing; `ray get-auth-token` prints it) to the head and the head to the workers; `ray job
# submit` from here sends it. Keep it so (no `auth_mode: disabled` here, no RAY_AUTH_MODE=disabled), and
# keep the ports off the network anyway: the dashboard and MLflow bind 127.0.0.1 on the head, and the
# nodes talk on their private addresses inside the security group Ray creates for the cluster (only SSH
# is open). MLflow has no login of its own (see docs/security.md).
# Reach the dashboard and MLflow through SSH port forwarding:
#   ray exec cluster.yaml 'mlflow server --backend-store-uri sqlite:////data/mlflow.db \
#       --artifacts-destination /data/artifacts --host 127.0.0.1 --port 5000' --tmux   # MLflow beside Ray
#   ray dashboard cluster.yaml          # forwards the head's 127.0.0.1:8265 to 127.0.0.1:8265 here
#   ray attach cluster.yaml -p 5000     # a shell on the head that also forwards MLflow to 127.0.0.1:5000
#   (or plainly: ssh -L 8265:127.0.0.1:8265 -L 5000:127.0.0.1:5000 ubuntu@HEAD_PUBLIC_IP)
#   ray job submit --address http://127.0.0.1:8265 --working-dir . \
#       --runtime-env-json '{"env_vars": {"MLFLOW_TRACKING_URI": "http://127.0.0.1:5000"}}' \
#       -- jsonwalker train --config configs/paper-mlp.yaml
#   (the driver runs on the head, so it reaches MLflow on the head's loopback)
#   ray down cluster.yaml
cluster_name: jsonwalker

provider:
  type: aws
  region: us-west-2                  # replace
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: ${REGISTRY}/jsonwalker:0.1.0        # deploy/Dockerfile: the head and the CPU workers
  container_name: jsonwalker
  pull_before_run: true
  run_options:                       # every node (no GPU flags here: see the gpu node type)
    - --ulimit nofile=65536:65536
  head_run_options:
    - -v /data:/data                 # the MLflow store on the head

max_workers: 9
upscaling_speed: 1.0
idle_timeout_minutes: 30

head_node_type: head
available_node_types:
  head:                              # the driver (routes fragments, writes MLflow) and Ray's own services
    resources: {CPU: 2}
    node_config:
      InstanceType: m5.2xlarge
      BlockDeviceMappings:
        - {DeviceName: /dev/sda1, Ebs: {VolumeSize: 200}}
  cpu:                               # rollout actors + the validation pool: resize to scale sampling
    min_workers: 2
    max_workers: 8
    resources: {CPU: 16}
    node_config:
      InstanceType: c5.4xlarge
  gpu:                               # the central learner (service.learner_gpu: auto asks for 1 GPU)
    min_workers: 1
    max_workers: 1
    resources: {CPU: 8, GPU: 1}
    node_config:
      InstanceType: g5.2xlarge       # the default Deep Learning AMI brings the NVIDIA container toolkit
    docker:
      worker_image: ${REGISTRY}/jsonwalker:0.1.0-gpu     # the CUDA build of deploy/Dockerfile
      worker_run_options:
        - --gpus all

head_start_ray_commands:
  - ray stop                         # inside the container: only this node's Ray
  - >-
    RAY_USAGE_STATS_ENABLED=0 RAY_worker_niceness=0 ray start --head --port=6379
    --dashboard-host=127.0.0.1 --dashboard-port=8265
    --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 RAY_worker_niceness=0 ray start --address=$RAY_HEAD_IP:6379
