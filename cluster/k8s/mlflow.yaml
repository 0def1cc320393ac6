# The tracking side on Kubernetes: namespace, credentials, PostgreSQL (backend store), MinIO (artifact
# store), a one-shot bucket job and the MLflow server, which proxies artifacts so that Ray pods only
# need http://mlflow.grasping.svc.cluster.local:5000 (as set in ../kuberay/raycluster.yaml).
#   kubectl apply -f cluster/k8s/mlflow.yaml
# Replace the Secret's values before using this anywhere shared.
apiVersion: v1
kind: Namespace
metadata:
  name: grasping
---
# Credentials of PostgreSQL and MinIO, read by the pods below as environment variables.
apiVersion: v1
kind: Secret
metadata:
  name: tracking-credentials
  namespace: grasping
type: Opaque
stringData:
  POSTGRES_PASSWORD: change-me
  MINIO_ROOT_USER: mlflow
  MINIO_ROOT_PASSWORD: change-me-too
---
# PostgreSQL: one replica with its own volume.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: postgres
  namespace: grasping
spec:
  serviceName: postgres
  replicas: 1
  selector:
    matchLabels: {app: postgres}
  template:
    metadata:
      labels: {app: postgres}
    spec:
      containers:
        - name: postgres
          image: postgres:15
          env:
            - {name: POSTGRES_USER, value: mlflow}
            - {name: POSTGRES_DB, value: mlflow}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: tracking-credentials, key: POSTGRES_PASSWORD}}
            # A subdirectory: the volume's root holds lost+found, which initdb refuses.
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          ports:
            - {containerPort: 5432, name: postgres}
          readinessProbe:
            exec: {command: ["pg_isready", "-U", "mlflow", "-d", "mlflow"]}
          volumeMounts:
            - {name: pgdata, mountPath: /var/lib/postgresql/data}
  volumeClaimTemplates:
    - metadata:
        name: pgdata
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: postgres
  namespace: grasping
spec:
  selector: {app: postgres}
  ports:
    - {name: postgres, port: 5432, targetPort: 5432}
---
# MinIO: the S3 API on 9000 for the MLflow server only (clients go through MLflow's proxy).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: minio-data
  namespace: grasping
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 200Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: minio
  namespace: grasping
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: minio}
  template:
    metadata:
      labels: {app: minio}
    spec:
      containers:
        - name: minio
          image: minio/minio:RELEASE.2025-04-22T22-12-26Z
          args: ["server", "/data", "--console-address", ":9001"]
          envFrom:
            - secretRef: {name: tracking-credentials}
          ports:
            - {containerPort: 9000, name: s3}
          readinessProbe:
            httpGet: {path: /minio/health/ready, port: 9000}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: minio-data}
---
apiVersion: v1
kind: Service
metadata:
  name: minio
  namespace: grasping
spec:
  selector: {app: minio}
  ports:
    - {name: s3, port: 9000, targetPort: 9000}
---
# One-shot: create the artifact bucket (idempotent; retried until MinIO is ready).
apiVersion: batch/v1
kind: Job
metadata:
  name: make-bucket
  namespace: grasping
spec:
  backoffLimit: 10
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: mc
          image: minio/mc:RELEASE.2025-04-16T18-13-26Z
          envFrom:
            - secretRef: {name: tracking-credentials}
          command: ["/bin/sh", "-c"]
          args:
            - >-
              mc alias set store http://minio:9000 "$MINIO_ROOT_USER" "$MINIO_ROOT_PASSWORD"
              && mc mb --ignore-existing store/mlflow
---
# The tracking server: the project's image (it has psycopg2 and boto3), four workers.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
  namespace: grasping
spec:
  replicas: 1
  selector:
    matchLabels: {app: mlflow}
  template:
    metadata:
      labels: {app: mlflow}
    spec:
      containers:
        - name: mlflow
          image: grasping-student:0.1.0
          command:
            - mlflow
            - server
            - --host=0.0.0.0
            - --port=5000
            - --workers=4
            - --backend-store-uri=postgresql+psycopg2://mlflow:$(POSTGRES_PASSWORD)@postgres:5432/mlflow
            - --artifacts-destination=s3://mlflow
          env:
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: tracking-credentials, key: POSTGRES_PASSWORD}}
            - {name: MLFLOW_S3_ENDPOINT_URL, value: "http://minio:9000"}
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: tracking-credentials, key: MINIO_ROOT_USER}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: tracking-credentials, key: MINIO_ROOT_PASSWORD}}
            - {name: MLFLOW_SERVER_ENABLE_JOB_EXECUTION, value: "false"}
          ports:
            - {containerPort: 5000, name: http}
          readinessProbe:
            httpGet: {path: /health, port: 5000}
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
  namespace: grasping
spec:
  selector: {app: mlflow}
  ports:
    - {name: http, port: 5000, targetPort: 5000}
