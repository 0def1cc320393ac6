"""grasping: the science of semi-supervised grasping (sim, real cell, data, nets, learning, studies).

Never imports ray or mlflow; the platform (``ablations``) drives it through ``grasping.context``.
"""
