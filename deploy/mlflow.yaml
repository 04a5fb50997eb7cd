# The MLflow tracking server beside the Ray cluster (Kubernetes). Only the training job's driver writes to
# it; jobs reach it as http://mlflow:5000 (MLFLOW_TRACKING_URI in the RayJob's runtime env). The store is
# SQLite on a volume and artifacts (checkpoints, LoggedModels, result tables) are served by the server
# itself (--serve-artifacts), so the job needs no bucket credentials.
#
#   kubectl apply -f deploy/mlflow.yaml
#   kubectl port-forward svc/mlflow 5000:5000      # the UI: http://127.0.0.1:5000
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mlflow-data
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
spec:
  replicas: 1                      # SQLite: exactly one server process
  selector:
    matchLabels: {app: mlflow}
  template:
    metadata:
      labels: {app: mlflow}
    spec:
      containers:
        - name: mlflow
          image: jsonwalker:0.1.0  # has mlflow; any image with mlflow>=3 works
          command: ["mlflow", "server",
                    "--backend-store-uri", "sqlite:////data/mlflow.db",
                    "--artifacts-destination", "/data/artifacts", "--serve-artifacts",
                    "--host", "0.0.0.0", "--port", "5000",
                    "--allowed-hosts", "mlflow,mlflow:5000,localhost:5000,127.0.0.1:5000"]
          env:
            - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
          ports:
            - containerPort: 5000
          volumeMounts:
            - {name: data, mountPath: /data}
          resources:
            requests: {cpu: "1", memory: 2Gi}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mlflow-data
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
spec:
  selector: {app: mlflow}
  ports:
    - port: 5000
      targetPort: 5000
