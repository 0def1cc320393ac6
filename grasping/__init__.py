"""grasping: the science of semi-supervised grasping (sim, real cell, data, nets, learning, studies).

A library: it never imports ray, mlflow or the platform (``ablations``, ``cellbook``). The platform calls
its step functions (``grasping.studies:NAME``, ``grasping.real_evaluation:evaluate_on_cell``), named in
study files, with a ``ctx`` that satisfies ``grasping.context.StepContext``.
"""
