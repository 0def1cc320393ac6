"""ablations: a platform for sweeps of step functions on Ray, tracked in MLflow, replayed in rerun.

Knows nothing of grasping: a study file names its steps by import path.
"""
