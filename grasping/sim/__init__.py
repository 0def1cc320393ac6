"""The simulated grasping cell (pybullet): the project's ground truth for data collection and evaluation."""

# First, before any module of the package imports pybullet: its import-time banner is silenced there.
import grasping.sim.bullet  # noqa: F401  (isort: skip)
from grasping.sim.cell import SimCell
from grasping.sim.config import SimConfig

__all__ = ["SimCell", "SimConfig"]
