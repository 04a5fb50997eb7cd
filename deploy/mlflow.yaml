# The MLflow tracking server beside the Ray cluster (Kubernetes). Only the training job's driver writes to
# it; jobs reach it as http://mlflow:5000 (MLFLOW_TRACKING_URI in the RayJob's runtime env). The store is
# SQLite on a volume and artifacts (checkpoints, LoggedModels, result tables) are served by the server
# itself (--serve-artifacts), so the job needs no bucket credentials.
#
#   export REGISTRY=registry.example.com/ml        # replace: where deploy/Dockerfile's images are
#   envsubst '$REGISTRY' < deploy/mlflow.yaml | kubectl apply -f -
#   kubectl port-forward svc/mlflow 5000:5000      # the UI: http://127.0.0.1:5000
#
# Security: the server has no login. It binds 0.0.0.0 inside its pod (its Service needs that), and the
# NetworkPolicy below admits only pods labelled jsonwalker.io/mlflow-client: "true" (the RayJob's head,
# where the driver runs); people come in by port-forward, which NetworkPolicy does not affect. For
# logins, run `mlflow server --app-name basic-auth` (needs mlflow[auth]; MLFLOW_AUTH_ADMIN_PASSWORD and
# MLFLOW_FLASK_SERVER_SECRET_KEY from a Secret; the job then sets MLFLOW_TRACKING_USERNAME/PASSWORD) or
# put an authenticating proxy in front.
#
# The pod runs as the image's `ray` user (uid 1000, group users = gid 100 in rayproject/ray images);
# fsGroup 100 makes the volume writable for it. SQLite allows one writer, hence one replica and the
# Recreate strategy: the old pod stops (and releases the ReadWriteOnce volume) before the new one starts.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mlflow-data
  labels: {app.kubernetes.io/part-of: jsonwalker}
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
  labels: {app: mlflow, app.kubernetes.io/part-of: jsonwalker}
spec:
  replicas: 1                      # SQLite: exactly one server process
  strategy:
    type: Recreate
  selector:
    matchLabels: {app: mlflow}
  template:
    metadata:
      labels: {app: mlflow, app.kubernetes.io/part-of: jsonwalker}
    spec:
      securityContext:
        runAsUser: 1000            # `ray` in rayproject/ray images
        runAsGroup: 100            # `users`
        runAsNonRoot: true
        fsGroup: 100               # the volume's files belong to gid 100: writable by `ray`
        fsGroupChangePolicy: OnRootMismatch
      containers:
        - name: mlflow
          image: ${REGISTRY}/jsonwalker:0.1.0  # has mlflow; any image with mlflow>=3 works
          command: ["mlflow", "server",
                    "--backend-store-uri", "sqlite:////data/mlflow.db",
                    "--artifacts-destination", "/data/artifacts", "--serve-artifacts",
                    "--host", "0.0.0.0", "--port", "5000",
                    "--allowed-hosts", "mlflow,mlflow:5000,localhost:5000,127.0.0.1:5000"]
          env:
            - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
          ports:
            - containerPort: 5000
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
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
  labels: {app.kubernetes.io/part-of: jsonwalker}
spec:
  selector: {app: mlflow}
  ports:
    - port: 5000
      targetPort: 5000
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: mlflow
  labels: {app.kubernetes.io/part-of: jsonwalker}
spec:
  podSelector:
    matchLabels: {app: mlflow}
  policyTypes: [Ingress]
  ingress:
    - from:                        # the training job's driver (the RayJob's head pod); label others to admit them
        - podSelector:
            matchLabels: {jsonwalker.io/mlflow-client: "true"}
      ports:
        - {protocol: TCP, port: 5000}
