"""Settings of the simulated grasping cell: scene, gripper, camera and physics, with named presets.

The presets differ in image resolution and scene size only; the physics is the same at every scale so
that a smoke test exercises the very pick that an evaluation at paper scale runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from grasping.geometry import Workspace
from grasping.sim.blocks import BLOCK_TYPES, mean_volume_units

BIN_CLEARANCE_M = 0.012
"""Gap between the camera's view and the bin's inner walls (blocks there are out of sight)."""

_PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {"image_px": 64, "n_blocks": 12},
    # 64 px (7 mm per pixel) keeps the cpu studies' networks within a 2-core budget; blocks stay 4-7 px wide.
    "cpu": {"image_px": 64, "n_blocks": 50},
    "paper": {"image_px": 338, "n_blocks": 50},
}


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"SimConfig.{name}={value!r}: must be a finite number in [{lo}, {hi}]")


def _check_pair(name: str, pair: tuple[float, float], lo: float, hi: float) -> None:
    if not isinstance(pair, tuple) or len(pair) != 2:
        raise ValueError(f"SimConfig.{name}={pair!r}: must be a (min, max) tuple")
    for v in pair:
        _check_range(name, v, lo, hi)
    if pair[0] > pair[1]:
        raise ValueError(f"SimConfig.{name}={pair!r}: min must not exceed max")


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated cell; two cells with equal configs and seeds behave the same."""

    image_px: int = 96
    """Heightmap side in pixels (paper: 338 for 45 cm, i.e. 1.33 mm per pixel)."""
    n_blocks: int = 50
    """Blocks dropped into the bin per scene (paper: 50)."""
    workspace_m: float = 0.45
    """Side of the square workspace seen by the camera (paper: 45 cm)."""
    margin_m: float = 0.06
    """Band along each edge where grasps are not allowed (paper: 6 cm)."""
    block_types: tuple[str, ...] = BLOCK_TYPES
    """Shapes to draw from, uniformly (paper: 7 types; the triangular prism was dropped)."""
    block_unit_m: float = 0.035
    """Base edge of a block before scaling (toy blocks: 3-4 cm; a cuboid's long side then nearly fills the stroke)."""
    block_scale: tuple[float, float] = (0.8, 1.25)
    """Uniform range of the random per-block scale factor."""
    block_density_kg_m3: tuple[float, float] = (400.0, 900.0)
    """Uniform range of block density (wood to dense plastic)."""
    block_friction: tuple[float, float] = (0.35, 0.8)
    """Uniform range of the blocks' lateral friction coefficient."""
    drop_spread_m: float = 0.30
    """Side of the square over the bin centre in which blocks are dropped."""
    drop_gap_m: float = 0.005
    """Vertical gap between blocks stacked in the air before the drop, so none start inside another."""
    stroke_m: float = 0.085
    """Full opening of the fingers (Robotiq 2F-85: 85 mm)."""
    pad_width_m: float = 0.022
    """Finger pad width across the closing axis (2F-85: about 22 mm)."""
    pad_thickness_m: float = 0.008
    """Finger thickness along the closing axis."""
    finger_length_m: float = 0.05
    """Finger length below the palm."""
    finger_force_n: float = 15.0
    """Force limit of each finger's position controller (2F-85: 20-235 N; above about 15 N pybullet's
    contacts let the lightest blocks squirt out of the fingers)."""
    finger_friction: float = 1.0
    """Lateral friction of the finger pads (rubber)."""
    close_speed_m_s: float = 0.2
    """Closing speed of each finger."""
    descend_speed_m_s: float = 0.4
    """Speed of the vertical approach."""
    lift_speed_m_s: float = 0.5
    """Speed of the lift after closing."""
    z_force_n: float = 40.0
    """Force limit of the vertical axis: the descent stalls on a block instead of crushing it."""
    grasp_depth_m: float = 0.018
    """How far below the 3x3 mean surface height the fingertips go."""
    min_tip_height_m: float = 0.003
    """Lowest fingertip height above the table (the gripper never scrapes the table)."""
    lift_m: float = 0.08
    """Lift after closing; a held block must rise with the gripper by at least half of it."""
    hold_s: float = 0.08
    """Time the lifted gripper holds still before success is judged (a slipping block falls)."""
    time_step_s: float = 1.0 / 240.0
    """Physics time step."""
    solver_iterations: int = 50
    """Constraint solver iterations per step while the gripper works (fewer lets light blocks squirt out)."""
    settle_solver_iterations: int = 10
    """Solver iterations while blocks settle and while the gripper descends (nothing is being held)."""
    active_radius_m: float = 0.10
    """During a pick, blocks farther than this from the grasp point (in the plane) are frozen in place.

    The gripper cannot reach them, and freezing keeps them out of the solver's island: in a 50-block pile
    every block touches every other through some chain, so without it the whole pile is solved at every
    step of every pick. They are released, and everything settles, right after the pick."""
    settle_max_s: float = 1.5
    """Upper bound on the simulated time allowed for a new scene to come to rest."""
    resettle_max_s: float = 0.5
    """Upper bound on the simulated time allowed for the scene to come to rest after a pick."""
    settle_speed_m_s: float = 0.01
    """A scene is at rest when every block moves slower than this."""
    camera_height_m: float = 1.0
    """Height of the (orthographic) camera above the table."""
    render_rgb: bool = True
    """Render colour along with depth (costs nothing extra in the tiny renderer)."""

    def __post_init__(self) -> None:
        if not isinstance(self.image_px, int) or not 8 <= self.image_px <= 1024:
            raise ValueError(f"SimConfig.image_px={self.image_px!r}: must be an integer in [8, 1024]")
        if not isinstance(self.n_blocks, int) or not 0 <= self.n_blocks <= 150:
            raise ValueError(f"SimConfig.n_blocks={self.n_blocks!r}: must be an integer in [0, 150]")
        _check_range("workspace_m", self.workspace_m, 0.1, 2.0)
        _check_range("margin_m", self.margin_m, 0.0, self.workspace_m / 2 - 0.01)
        if not isinstance(self.block_types, tuple) or not self.block_types:
            raise ValueError(f"SimConfig.block_types={self.block_types!r}: must be a non-empty tuple of {BLOCK_TYPES}")
        for t in self.block_types:
            if t not in BLOCK_TYPES:
                raise ValueError(f"SimConfig.block_types: unknown block type {t!r}; allowed: {BLOCK_TYPES}")
        _check_range("block_unit_m", self.block_unit_m, 0.005, 0.1)
        _check_pair("block_scale", self.block_scale, 0.2, 5.0)
        _check_pair("block_density_kg_m3", self.block_density_kg_m3, 10.0, 20000.0)
        _check_pair("block_friction", self.block_friction, 0.0, 3.0)
        _check_range("drop_spread_m", self.drop_spread_m, 0.0, self.workspace_m)
        _check_range("stroke_m", self.stroke_m, 0.01, 0.3)
        _check_range("pad_width_m", self.pad_width_m, 0.002, 0.1)
        _check_range("pad_thickness_m", self.pad_thickness_m, 0.002, 0.05)
        _check_range("finger_length_m", self.finger_length_m, 0.01, 0.2)
        _check_range("finger_force_n", self.finger_force_n, 0.1, 1000.0)
        _check_range("finger_friction", self.finger_friction, 0.0, 3.0)
        _check_range("close_speed_m_s", self.close_speed_m_s, 0.005, 2.0)
        _check_range("descend_speed_m_s", self.descend_speed_m_s, 0.01, 5.0)
        _check_range("lift_speed_m_s", self.lift_speed_m_s, 0.01, 5.0)
        _check_range("z_force_n", self.z_force_n, 1.0, 10000.0)
        _check_range("grasp_depth_m", self.grasp_depth_m, 0.0, self.finger_length_m)
        _check_range("min_tip_height_m", self.min_tip_height_m, 0.0, 0.05)
        _check_range("lift_m", self.lift_m, 0.02, 0.5)
        _check_range("hold_s", self.hold_s, 0.0, 5.0)
        _check_range("time_step_s", self.time_step_s, 1e-4, 0.02)
        for name in ("solver_iterations", "settle_solver_iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 500:
                raise ValueError(f"SimConfig.{name}={v!r}: must be an integer in [1, 500]")
        _check_range("settle_max_s", self.settle_max_s, 0.0, 20.0)
        _check_range("resettle_max_s", self.resettle_max_s, 0.0, 20.0)
        _check_range("settle_speed_m_s", self.settle_speed_m_s, 1e-5, 1.0)
        _check_range("camera_height_m", self.camera_height_m, 0.5, 10.0)
        _check_range("drop_gap_m", self.drop_gap_m, 0.0, 0.1)
        reach = self.stroke_m / 2 + self.pad_thickness_m + self.pad_width_m
        _check_range("active_radius_m", self.active_radius_m, reach, 10.0)
        # the blocks must fit in the bin: at half packing, no higher than 10 cm over its whole floor
        per_block = mean_volume_units(self.block_types) * (self.block_unit_m * self.block_scale[1]) ** 3
        capacity = 0.5 * 0.10 * (self.workspace_m + 2 * BIN_CLEARANCE_M) ** 2
        if self.n_blocks * per_block > capacity:
            raise ValueError(
                f"SimConfig.n_blocks={self.n_blocks}: {self.n_blocks * per_block * 1e3:.2f} L of blocks (at the "
                f"largest scale) cannot fit in the bin ({capacity * 1e3:.2f} L); with these block_types, "
                f"block_unit_m and block_scale n_blocks must be in [0, {int(capacity // per_block)}]"
            )

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> SimConfig:
        """The named preset (``smoke``, ``cpu``, ``paper``), with optional field overrides."""
        if name not in _PRESETS:
            raise ValueError(f"SimConfig.preset: unknown preset {name!r}; allowed: {sorted(_PRESETS)}")
        known = {f.name for f in fields(cls)}
        for key in overrides:
            if key not in known:
                raise ValueError(f"SimConfig.preset: unknown field {key!r}; allowed: {sorted(known)}")
        return replace(cls(**_PRESETS[name]), **overrides)

    @property
    def workspace(self) -> Workspace:
        half = self.workspace_m / 2
        return Workspace(
            size_px=self.image_px, x_min_m=-half, y_min_m=-half, side_m=self.workspace_m, margin_m=self.margin_m
        )
