# Ray cluster launcher config for the compute side: `ray up cluster/ray.yaml`, then from a laptop
#   ray attach cluster/ray.yaml --port-forward 6379   (or a VPN to the head)
#   ablations sweep experiments/quickstart.yaml --scale paper --address HEAD:6379 \
#       --tracking-uri http://MLFLOW_HOST:5000
# The driver ships the laptop's checkout to the workers (Ray runtime env), so the image only needs the
# dependencies; its own copy of the code is a fallback. The robot cell joins separately with
# cluster/join_cell.sh (it is a physical machine, not a cloud instance).
cluster_name: grasping-student

# Upper bound on worker nodes of all types together.
max_workers: 8
# Scale up in steps of at most this fraction of the current size.
upscaling_speed: 1.0
# Worker nodes idle this long are terminated.
idle_timeout_minutes: 10

# Every node runs the project's image (cluster/Dockerfile), pushed to a registry the nodes can pull.
docker:
  image: grasping-student:0.1.0
  container_name: ray
  pull_before_run: true
  # --gpus all is ignored on CPU-only instances by the NVIDIA container toolkit's runtime.
  run_options: ["--ulimit nofile=65536:65536", "--shm-size=8g", "--gpus all"]

provider:
  type: aws
  region: eu-central-1
  # Stopped nodes keep their EBS volume (and pulled image): restarts are faster.
  cache_stopped_nodes: true

auth:
  ssh_user: ubuntu

available_node_types:
  # The head runs the driver's connections and GCS only: no trials (num_cpus 0 below).
  head:
    resources: {CPU: 0}
    node_config:
      InstanceType: m5.xlarge
      # An Ubuntu AMI with Docker and the NVIDIA container toolkit (e.g. AWS Deep Learning Base).
      ImageId: latest_dlami
  # CPU workers: data collection in simulation, evaluation pools of pybullet actors.
  cpu_worker:
    min_workers: 0
    max_workers: 6
    resources: {}
    node_config:
      InstanceType: c6i.4xlarge
      ImageId: latest_dlami
  # GPU workers: teacher, student and affordance training at the paper scale.
  gpu_worker:
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      ImageId: latest_dlami

head_node_type: head

# Nothing to copy: code travels with each sweep's runtime environment.
file_mounts: {}
setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    ray start --head --port=6379 --num-cpus=0 --ray-client-server-port=10001
    --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1 --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
