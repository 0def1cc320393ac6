# KubeRay RayJob: one sweep submitted to the RayCluster of raycluster.yaml (selected by name), e.g. from
# CI: `kubectl apply -f cluster/kuberay/rayjob.yaml`. The entrypoint is the same command as on a laptop;
# inside the job RAY_ADDRESS points at the cluster, so `ablations sweep` ships the image's checkout as
# the job's runtime environment and logs to the MLflow service. Rerunning the job resumes the sweep:
# finished trials are reused by their content keys.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: quickstart-paper
  namespace: grasping
spec:
  # Run on the existing cluster instead of creating one per job.
  clusterSelector:
    ray.io/cluster: grasping
  entrypoint: >-
    ablations sweep experiments/quickstart.yaml --scale paper
    --tracking-uri http://mlflow.grasping.svc.cluster.local:5000
  # The job's code: the image's checkout, uploaded by the submitter (experiments/ resolves against it).
  runtimeEnvYAML: |
    working_dir: /app
  # The pod that runs `ray job submit`; the driver itself runs on the head.
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: submitter
          image: grasping-student:0.1.0
  # A sweep that exits non-zero (a trial failed) is reported as a failed job; rerun it to resume.
  backoffLimit: 0
