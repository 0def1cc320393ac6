# KubeRay RayCluster: a long-lived Ray cluster on Kubernetes (install the KubeRay operator first).
#   kubectl apply -f cluster/k8s/mlflow.yaml -f cluster/kuberay/raycluster.yaml
# Sweeps reach it as a RayJob (rayjob.yaml) or from a laptop through `kubectl port-forward` to the head's
# port 6379 with `ablations sweep ... --address 127.0.0.1:6379 --tracking-uri http://...`.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: grasping
  namespace: grasping
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    # The head schedules no trials (num-cpus 0): it only coordinates.
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
      disable-usage-stats: "true"
    template:
      spec:
        containers:
          - name: ray-head
            image: grasping-student:0.1.0
            env:
              # Trials log to the cluster's MLflow server (k8s/mlflow.yaml), never to a local store.
              - {name: MLFLOW_TRACKING_URI, value: "http://mlflow.grasping.svc.cluster.local:5000"}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "2", memory: 8Gi}
  workerGroupSpecs:
    # CPU workers: simulation, data collection, evaluation pools.
    - groupName: cpu
      replicas: 2
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        disable-usage-stats: "true"
      template:
        spec:
          containers:
            - name: ray-worker
              image: grasping-student:0.1.0
              env:
                - {name: MLFLOW_TRACKING_URI, value: "http://mlflow.grasping.svc.cluster.local:5000"}
              resources:
                requests: {cpu: "8", memory: 16Gi}
                limits: {cpu: "8", memory: 16Gi}
    # GPU workers: training at the paper scale.
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 2
      rayStartParams:
        disable-usage-stats: "true"
      template:
        spec:
          containers:
            - name: ray-worker
              image: grasping-student:0.1.0
              env:
                - {name: MLFLOW_TRACKING_URI, value: "http://mlflow.grasping.svc.cluster.local:5000"}
              resources:
                requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
    # The robot cell: exactly one pod, on the Kubernetes node wired to the UR5e and the camera, offering
    # the `robot_cell` resource that hardware stages ask for (so they run there and only there).
    - groupName: cell
      replicas: 1
      minReplicas: 1
      maxReplicas: 1
      rayStartParams:
        num-gpus: "0"
        resources: '"{\"robot_cell\": 1}"'
        disable-usage-stats: "true"
      template:
        spec:
          nodeSelector:
            grasping/robot-cell: "true"
          # The arm's RTDE interface and the camera are on the host's network and USB bus.
          hostNetwork: true
          containers:
            - name: ray-worker
              image: grasping-student:0.1.0
              env:
                - {name: MLFLOW_TRACKING_URI, value: "http://mlflow.grasping.svc.cluster.local:5000"}
              securityContext:
                privileged: true
              resources:
                requests: {cpu: "4", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
