# The one image every part of the cluster runs: Ray head and workers (cluster launcher and KubeRay),
# the robot cell's Ray node, and the MLflow tracking server. Build it from the checkout's root:
#   docker build -f cluster/Dockerfile -t grasping-student:0.1.0 .
# then push it to a registry the cluster pulls from and use that name in the files next to this one.
FROM python:3.11-slim

# git: MLflow tags runs with the commit; libgl/libglib: OpenCV's and pybullet's shared libraries.
RUN apt-get update \
    && apt-get install -y --no-install-recommends git libgl1 libglib2.0-0 procps \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Dependencies first (a code change does not reinstall torch), then the code.
COPY pyproject.toml README.md ./
COPY grasping grasping
COPY platform platform
COPY dashboards dashboards
COPY experiments experiments
# psycopg2: MLflow's PostgreSQL backend store. boto3: its S3 (MinIO) artifact store.
RUN pip install --no-cache-dir -e . "psycopg2-binary>=2.9" "boto3>=1.34" \
    && rerun analytics disable || true

ENV RAY_USAGE_STATS_ENABLED=0 \
    PYTHONUNBUFFERED=1 \
    MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT=true
# Ray GCS, Ray client, MLflow.
EXPOSE 6379 10001 5000
CMD ["bash"]
