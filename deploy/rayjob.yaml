# A KubeRay RayJob: a Ray cluster (CPU head, CPU rollout workers, one GPU node for the learner) created
# for one training job, running the same entry point as everywhere else, then torn down.
#
#   kubectl apply -f deploy/mlflow.yaml                 # once: the tracking server the job logs to
#   kubectl apply -f deploy/rayjob.yaml
#   kubectl logs -f job/jsonwalker-train                # the submitter's log = the job's progress lines
#   kubectl port-forward svc/mlflow 5000:5000           # MLflow UI: http://127.0.0.1:5000
#
# The driver runs on the head (it only routes fragments and writes MLflow); the learner actor asks for
# one GPU, so Ray places it on the gpu group's node (service.learner_gpu: auto); rollout and validation
# actors take the CPUs. Resize the cpu group (replicas x cpu) to scale sampling.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: jsonwalker-train
spec:
  entrypoint: jsonwalker train --config configs/paper-mlp.yaml
  runtimeEnvYAML: |
    working_dir: /app
    env_vars:
      MLFLOW_TRACKING_URI: http://mlflow:5000
      RAY_JOB_STOP_WAIT_TIME_S: "120"     # on stop, time for the final checkpoint before SIGKILL
      RAY_USAGE_STATS_ENABLED: "0"
      MLFLOW_DISABLE_TELEMETRY: "true"
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 172800
  submissionMode: K8sJobMode
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "2"                     # the driver and Ray's own services
      template:
        spec:
          containers:
            - name: ray-head
              image: jsonwalker:0.1.0
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
    workerGroupSpecs:
      - groupName: cpu                    # rollout actors + the validation pool
        replicas: 4
        minReplicas: 1
        maxReplicas: 16
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: jsonwalker:0.1.0
                resources:
                  requests: {cpu: "16", memory: 32Gi}
                  limits: {cpu: "16", memory: 32Gi}
      - groupName: gpu                    # the central learner
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          num-gpus: "1"
        template:
          spec:
            containers:
              - name: ray-worker
                image: jsonwalker:0.1.0-gpu
                resources:
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
