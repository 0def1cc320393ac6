"""Learning: teacher (imitation), pseudo-labels, student, affordance proxy, training loop, metrics.

Import the submodules directly (``grasping.learning.teacher`` ...). This package file only re-exports
the configs, so that ``grasping.nets`` can import them without a cycle.
"""

from grasping.learning.config import NetConfig, TrainConfig

__all__ = ["NetConfig", "TrainConfig"]
