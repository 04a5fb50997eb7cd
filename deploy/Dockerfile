# jsonwalker on Ray: one image for the head, the workers and the job (KubeRay RayJob, `ray up`), and a
# CUDA build of it for the GPU node only. Images are named with the registry you push them to: set
# REGISTRY (e.g. registry.example.com/ml) here and when applying deploy/*.yaml (envsubst '$REGISTRY'),
# so that no node resolves a bare `jsonwalker:TAG` from a registry you did not choose.
#
#   export REGISTRY=registry.example.com/ml        # replace
#   docker build -f deploy/Dockerfile -t ${REGISTRY}/jsonwalker:0.1.0 .                        # CPU
#   docker build -f deploy/Dockerfile -t ${REGISTRY}/jsonwalker:0.1.0-gpu \
#       --build-arg BASE=docker.io/rayproject/ray:2.61.0-py311-gpu --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124 .
#   docker push ${REGISTRY}/jsonwalker:0.1.0 && docker push ${REGISTRY}/jsonwalker:0.1.0-gpu
#
# The base image brings Python 3.11 and Ray; the project pins its own Ray range (ray[default]>=2.40), so
# keep the base's Ray version and the cluster's the same. Bodies and the paper dataset ship inside the
# package, configs/ is copied beside it (the job runs `jsonwalker train --config configs/X.yaml` in /app).
# The base runs as `ray` (uid 1000, group users = gid 100): deploy/mlflow.yaml's fsGroup relies on it.
ARG BASE=docker.io/rayproject/ray:2.61.0-py311
FROM ${BASE}

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV RAY_USAGE_STATS_ENABLED=0 \
    MLFLOW_DISABLE_TELEMETRY=true \
    SDL_VIDEODRIVER=dummy \
    PYTHONUNBUFFERED=1

USER root
WORKDIR /app
COPY pyproject.toml README.md ./
COPY bodies/ bodies/
COPY learner/ learner/
COPY service/ service/
COPY jsonwalker/ jsonwalker/
COPY configs/ configs/
RUN chown -R ray:users /app
USER ray
RUN pip install --no-cache-dir "torch>=2.2,<2.14" --index-url ${TORCH_INDEX} \
 && pip install --no-cache-dir . \
 && jsonwalker bodies list > /dev/null
