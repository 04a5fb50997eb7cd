# A KubeRay RayJob: a Ray cluster (CPU head, CPU rollout workers, one GPU node for the learner) created
# for one training job, running the same entry point as everywhere else, then torn down; and the
# NetworkPolicy that keeps its Ray ports to its own pods.
#
#   export REGISTRY=registry.example.com/ml             # replace: where deploy/Dockerfile's images are
#   envsubst '$REGISTRY' < deploy/mlflow.yaml | kubectl apply -f -    # once: the tracking server
#   envsubst '$REGISTRY' < deploy/rayjob.yaml | kubectl apply -f -
#   kubectl logs -f job/jsonwalker-train                # the submitter's log = the job's progress lines
#   kubectl port-forward svc/mlflow 5000:5000           # MLflow UI: http://127.0.0.1:5000
#   kubectl port-forward svc/$(kubectl get rayjob jsonwalker-train -o jsonpath='{.status.rayClusterName}')-head-svc \
#       8265:8265                                       # Ray dashboard: http://127.0.0.1:8265
#
# The driver runs on the head (it only routes fragments and writes MLflow); the learner actor asks for
# one GPU, so Ray places it on the gpu group's node (service.learner_gpu: auto); rollout and validation
# actors take the CPUs. Resize the cpu group (replicas x cpu) to scale sampling.
#
# Security: whoever reaches the Ray ports with the cluster's token (or any Ray with authentication off)
# runs code in the cluster; the dashboard's job API (8265) runs any command it is sent. Ray 2.61 turns
# token authentication on by default (RAY_AUTH_MODE=token); authOptions below has KubeRay (>= 1.5.1)
# generate the token into a Secret and give it to the Ray pods and the submitter (older KubeRay: create
# the Secret yourself and set RAY_AUTH_MODE=token and RAY_AUTH_TOKEN from it on every container). The
# head binds 0.0.0.0 inside its pod (the operator and the submitter reach it by its Service), so the
# NetworkPolicy below admits only this job's Ray pods (label app.kubernetes.io/name: jsonwalker-ray,
# every port: Ray nodes talk on many), the submitter pod (8265) and the KubeRay operator (8265: it polls
# the job's status). Port-forwarding is not affected. It needs a CNI that enforces NetworkPolicy
# (Calico, Cilium, ...). Only the head carries jsonwalker.io/mlflow-client: "true", which
# deploy/mlflow.yaml's policy lets reach MLflow.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: jsonwalker-train
  labels: {app.kubernetes.io/part-of: jsonwalker}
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
  submitterPodTemplate:                   # KubeRay's default, plus the label the NetworkPolicy admits
    metadata:
      labels:
        app.kubernetes.io/name: jsonwalker-submitter
        app.kubernetes.io/part-of: jsonwalker
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter         # no command: KubeRay fills in `ray job submit ... -- entrypoint`
          image: ${REGISTRY}/jsonwalker:0.1.0
          resources:
            requests: {cpu: 500m, memory: 200Mi}
            limits: {cpu: "1", memory: 1Gi}
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions: {mode: token}            # KubeRay >= 1.5.1: a generated token, RAY_AUTH_MODE=token on all pods
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"         # inside the pod; the NetworkPolicy decides who gets there
        num-cpus: "2"                     # the driver and Ray's own services
      template:
        metadata:
          labels:
            app.kubernetes.io/name: jsonwalker-ray
            app.kubernetes.io/part-of: jsonwalker
            jsonwalker.io/mlflow-client: "true"   # the driver runs here
        spec:
          containers:
            - name: ray-head
              image: ${REGISTRY}/jsonwalker:0.1.0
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
          metadata:
            labels:
              app.kubernetes.io/name: jsonwalker-ray
              app.kubernetes.io/part-of: jsonwalker
          spec:
            containers:
              - name: ray-worker
                image: ${REGISTRY}/jsonwalker:0.1.0
                resources:
                  requests: {cpu: "16", memory: 32Gi}
                  limits: {cpu: "16", memory: 32Gi}
      - groupName: gpu                    # the central learner: the CUDA image, and the only GPU request
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          num-gpus: "1"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: jsonwalker-ray
              app.kubernetes.io/part-of: jsonwalker
          spec:
            containers:
              - name: ray-worker
                image: ${REGISTRY}/jsonwalker:0.1.0-gpu
                resources:
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: jsonwalker-ray
  labels: {app.kubernetes.io/part-of: jsonwalker}
spec:
  podSelector:                            # the head and the workers of the job's Ray cluster
    matchLabels: {app.kubernetes.io/name: jsonwalker-ray}
  policyTypes: [Ingress]
  ingress:
    - from:                               # Ray nodes among themselves: GCS, raylets, object manager, workers
        - podSelector:
            matchLabels: {app.kubernetes.io/name: jsonwalker-ray}
    - from:                               # `ray job submit` from the submitter pod
        - podSelector:
            matchLabels: {app.kubernetes.io/name: jsonwalker-submitter}
      ports:
        - {protocol: TCP, port: 8265}
    - from:                               # the KubeRay operator, in whatever namespace it runs (narrow it:
        - namespaceSelector: {}           # matchLabels: {kubernetes.io/metadata.name: <its namespace>})
          podSelector:
            matchLabels: {app.kubernetes.io/name: kuberay-operator}
      ports:
        - {protocol: TCP, port: 8265}
