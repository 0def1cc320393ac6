"""The simulated grasping cell (pybullet): the project's ground truth for data collection and evaluation."""

from grasping.sim.cell import SimCell
from grasping.sim.config import SimConfig

__all__ = ["SimCell", "SimConfig"]
