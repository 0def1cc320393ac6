# The tracking side on one machine (a lab server): MLflow's server over PostgreSQL (runs, params,
# metrics) and MinIO (artifacts: datasets, models, episode recordings), with the server proxying
# artifacts so that clients need only its URL.
#   docker compose -f cluster/compose.yaml up -d
#   ablations sweep experiments/quickstart.yaml --tracking-uri http://THIS_HOST:5000 --address HEAD:6379
# Passwords come from the environment (a .env file next to this one); the defaults are for a laptop.
name: grasping-tracking

services:
  # Backend store. Its port stays inside the compose network.
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mlflow}
      POSTGRES_DB: mlflow
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      retries: 20
    restart: unless-stopped

  # Artifact store (S3 API). The console on 9001 is bound to loopback only.
  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mlflow}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-mlflow-minio}
    volumes:
      - miniodata:/data
    ports:
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 20
    restart: unless-stopped

  # One-shot: create the artifact bucket (idempotent).
  make-bucket:
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    depends_on:
      minio: {condition: service_healthy}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set store http://minio:9000 "$${MINIO_ROOT_USER}" "$${MINIO_ROOT_PASSWORD}"
        && mc mb --ignore-existing store/mlflow
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mlflow}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-mlflow-minio}

  # The tracking server every driver and worker talks to (the project's image has psycopg2 and boto3).
  # Four workers: a sweep's trials log concurrently.
  mlflow:
    image: grasping-student:0.1.0
    depends_on:
      postgres: {condition: service_healthy}
      make-bucket: {condition: service_completed_successfully}
    command:
      - mlflow
      - server
      - --host=0.0.0.0
      - --port=5000
      - --workers=4
      - --backend-store-uri=postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD:-mlflow}@postgres:5432/mlflow
      - --artifacts-destination=s3://mlflow
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-mlflow}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-mlflow-minio}
      # Sweeps do not use MLflow's job execution; it would start extra consumer processes.
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
    ports:
      - "5000:5000"
    restart: unless-stopped

volumes:
  pgdata: {}
  miniodata: {}
