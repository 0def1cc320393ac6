"""Value types shared by sim, real, data, learning and evaluation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from grasping.geometry import Workspace


@dataclass(frozen=True)
class Grasp:
    """A top-down grasp as a network sees it: pixel and angle index on an ``n_angles`` grid."""

    row: int
    col: int
    angle_index: int
    n_angles: int
    score: float | None = None
    """The policy's score for this grasp, when a policy chose it."""


@dataclass
class Observation:
    """What a cell shows a policy: the same type for the pybullet cell and the real one."""

    depth_m: np.ndarray
    """float32 (H, W) heightmap, metres above the table; never NaN."""
    workspace: Workspace
    rgb: np.ndarray | None = None
    """uint8 (H, W, 3) colour heightmap aligned with ``depth_m``, when the cell has colour."""
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PickOutcome:
    """The result of executing one grasp on a cell."""

    grasp: Grasp
    success: bool
    pose: tuple[float, float, float, float]
    """Executed gripper pose (x, y, z, yaw) in the cell frame, metres and radians."""
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class Attempt:
    """One grasp attempt as stored in a dataset (one row of the on-disk format)."""

    scene_id: str
    depth_m: np.ndarray
    row: int
    col: int
    angle_index: int
    n_angles: int
    success: bool
    source: str
    """Who chose the grasp: ``human`` (oracle / person), ``robot`` (exploration), ``teacher`` (pseudo-label)."""
    rgb: np.ndarray | None = None


Policy = Callable[[Observation], Grasp]
"""The policy contract, the same for sim and real: an observation in, a grasp out."""
