"""``SimCell``: the pybullet grasping cell behind the same ``Cell`` protocol as the real UR5e cell.

A pick follows the paper's procedure: the grasp pixel gives (x, y), the grasp height is the mean of the
3x3 depth patch around it, the fingers open to the full 85 mm stroke, the gripper descends (fingertips
``grasp_depth_m`` below that surface, never into the table), closes under a force limit, lifts, holds,
and succeeds only when a block rose with it and still hangs on the fingers after the hold. A block so
lifted goes to the output box (it leaves the scene). The cell accepts grasps on any angle grid
(``Grasp.n_angles``); ``grasp_at`` turns a continuous pose into a grasp on whichever grid is wanted.

Speed comes from never simulating what cannot matter (see ``SimConfig.active_radius_m`` and
``SimWorld.settle``), from teleporting through free space, and from rendering only when the scene changed.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from grasping.geometry import AngleGrid, Workspace, gripper_yaw
from grasping.sim.assets import JOINT_FINGER_LEFT, JOINT_FINGER_RIGHT
from grasping.sim.camera import Render
from grasping.sim.config import SimConfig
from grasping.sim.scene_state import BlockRecord
from grasping.sim.world import SimWorld
from grasping.types import Grasp, Observation, PickOutcome

_APPROACH_CLEARANCE_M = 0.01


def check_grasp(grasp: Grasp, workspace: Workspace) -> None:
    """Raise ValueError naming the bad field unless ``grasp`` is executable in ``workspace``."""
    if not isinstance(grasp, Grasp):
        raise ValueError(f"pick: expected a grasping.types.Grasp, got {type(grasp).__name__}")
    n, m = workspace.size_px, workspace.margin_px
    n_angles = grasp.n_angles if isinstance(grasp.n_angles, (int, np.integer)) else None
    allowed = {
        "row": f"in [{m}, {n - m - 1}]",
        "col": f"in [{m}, {n - m - 1}]",
        "angle_index": f"in [0, {n_angles - 1}]" if n_angles and n_angles >= 1 else "in [0, n_angles - 1]",
        "n_angles": ">= 1",
    }
    for name in ("n_angles", "row", "col", "angle_index"):
        v = getattr(grasp, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"Grasp.{name}={v!r}: must be an integer {allowed[name]}")
    if grasp.n_angles < 1:
        raise ValueError(f"Grasp.n_angles={grasp.n_angles}: must be an integer >= 1")
    AngleGrid(int(grasp.n_angles)).check(grasp.angle_index)
    for name in ("row", "col"):
        v = int(getattr(grasp, name))
        if not 0 <= v < n:
            raise ValueError(
                f"Grasp.{name}={v}: outside the {n}x{n} image [0, {n - 1}]; grasps must lie in "
                f"[{m}, {n - m - 1}] (inside the margins)"
            )
        if not m <= v < n - m:
            raise ValueError(
                f"Grasp.{name}={v}: inside the {workspace.margin_m * 100:.0f} cm margin where grasping is not "
                f"allowed; must be in [{m}, {n - m - 1}]"
            )
    if grasp.score is not None and not math.isfinite(float(grasp.score)):
        raise ValueError(f"Grasp.score={grasp.score!r}: must be finite or None")


class SimCell:
    """A simulated cell: ``with SimCell(config=SimConfig.preset('smoke'), seed=0) as cell: ...``."""

    def __init__(self, config: SimConfig | None = None, *, seed: int = 0) -> None:
        if config is not None and not isinstance(config, SimConfig):
            raise ValueError(f"SimCell config: expected a SimConfig, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"SimCell seed={seed!r}: must be a non-negative integer")
        self.config = config if config is not None else SimConfig.preset("smoke")
        self.seed = int(seed)
        self._world: SimWorld | None = None
        self._render: Render | None = None
        self._render_key: tuple[int, int] | None = None
        self.picks = 0
        self.successes = 0
        self.picks_in_scene = 0
        self.timings: dict[str, float] = defaultdict(float)
        """Seconds spent per phase (render, reset, descend, close, lift, hold, settle): where time goes."""
        self.counts: dict[str, int] = defaultdict(int)
        """Physics steps per phase (``<phase>_steps``), renders, resets and frozen blocks summed over picks."""

    # -- lifecycle -------------------------------------------------------------------------------------
    def open(self) -> SimCell:
        if self._world is None:
            self._world = SimWorld(self.config, seed=self.seed)
            self.reset_scene()
        return self

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None
            self._render = None

    def __enter__(self) -> SimCell:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def world(self) -> SimWorld:
        """The simulated world (ground truth of the blocks); opens the cell if needed."""
        self.open()
        assert self._world is not None
        return self._world

    @property
    def workspace(self) -> Workspace:
        return self.config.workspace

    # -- Cell protocol ---------------------------------------------------------------------------------
    def reset_scene(self, scene_index: int | None = None) -> None:
        """A fresh scene: the next one, or scene ``scene_index`` of this cell's seed (a pure function of
        the two, so an evaluation can hand episodes to any cell of the same config and seed)."""
        t = time.perf_counter()
        steps = self.world.reset_scene(scene_index)
        self.timings["reset"] += time.perf_counter() - t
        self.counts["reset_steps"] += steps
        self.counts["resets"] += 1
        self.picks_in_scene = 0

    def restore(self, records: Sequence[BlockRecord], *, scene_index: int = 0) -> None:
        """Put the bin in a captured state (``SimWorld.capture``, e.g. one of a bank's), as the scene
        ``scene_index``; the next pick is the state's first."""
        t = time.perf_counter()
        self.world.restore(tuple(records), scene_index=scene_index)
        self.timings["reset"] += time.perf_counter() - t
        self.counts["resets"] += 1
        self.picks_in_scene = 0

    def _current_render(self) -> Render:
        w = self.world
        key = (id(w), w.version)
        if self._render is None or self._render_key != key:
            t = time.perf_counter()
            self._render = w.render()
            self._render_key = key
            self.timings["render"] += time.perf_counter() - t
            self.counts["renders"] += 1
        return self._render

    def observe(self) -> Observation:
        r = self._current_render()
        w = self.world
        return Observation(
            depth_m=r.depth_m.copy(),
            workspace=self.workspace,
            rgb=None if r.rgb is None else r.rgb.copy(),
            info={
                "scene_index": w.scene_index,
                "pick_index": self.picks_in_scene,
                "blocks_left": len(w.blocks),
                "segmentation": r.segmentation.copy(),
                "scene": w.snapshot(),
            },
        )

    def grasp_at(self, x_m: float, y_m: float, angle_rad: float, *, n_angles: int = 16) -> Grasp:
        """The grasp on an ``n_angles`` grid nearest to a continuous pose (closing-axis angle, image convention)."""
        for name, v in (("x_m", x_m), ("y_m", y_m), ("angle_rad", angle_rad)):
            if not math.isfinite(float(v)):
                raise ValueError(f"grasp_at {name}={v!r}: must be finite")
        row, col = self.workspace.metre_to_pixel(x_m, y_m)
        return Grasp(row=row, col=col, angle_index=AngleGrid(n_angles).index(angle_rad), n_angles=n_angles)

    def pick(self, grasp: Grasp) -> PickOutcome:
        check_grasp(grasp, self.workspace)
        w, cfg = self.world, self.config
        depth = self._current_render().depth_m
        r, c = int(grasp.row), int(grasp.col)
        z_surface = float(depth[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].mean())
        x, y = (float(v) for v in self.workspace.pixel_to_metre(r, c))
        yaw = gripper_yaw(AngleGrid(int(grasp.n_angles)).angle(int(grasp.angle_index)))
        tip_target = max(z_surface - cfg.grasp_depth_m, cfg.min_tip_height_m)
        outcome_info = self._execute(x, y, yaw, tip_target)
        outcome_info.update(z_surface_m=z_surface, scene_index=w.scene_index, pick_index=self.picks_in_scene)
        self.picks += 1
        self.picks_in_scene += 1
        self.successes += int(outcome_info["success"])
        return PickOutcome(
            grasp=grasp, success=bool(outcome_info.pop("success")), pose=(x, y, tip_target, yaw), info=outcome_info
        )

    def _execute(self, x: float, y: float, yaw: float, tip_target: float) -> dict[str, Any]:
        w, cfg = self.world, self.config
        g = w.gripper
        assert g is not None
        tm = self.timings
        reach = cfg.stroke_m / 2 + cfg.pad_thickness_m + cfg.pad_width_m
        approach = max(tip_target, w.max_height_near(x, y, reach)) + _APPROACH_CLEARANCE_M
        bottoms = {b: w.block_bottom_z(b) for b in w.blocks}
        t0 = time.perf_counter()
        frozen = w.freeze_outside(x, y, cfg.active_radius_m)
        g.teleport(x=x, y=y, z=approach, yaw=yaw, opening=1.0)
        w.set_solver_iterations(cfg.settle_solver_iterations)
        down = g.descend(tip_target)
        t1 = time.perf_counter()
        tip_reached = g.tip_height()
        fingers = g.finger_positions()
        # holding light blocks needs a converged solver, or pybullet lets them squirt out of the fingers
        w.set_solver_iterations(cfg.solver_iterations)
        closed = g.close()
        t2 = time.perf_counter()
        opening_closed = g.opening_m()
        up = g.lift(cfg.lift_m)
        t3 = time.perf_counter()
        hold_steps = int(round(cfg.hold_s / cfg.time_step_s))
        w.step(hold_steps)
        t4 = time.perf_counter()
        held = self._held_blocks(bottoms)
        for body in held:
            w.remove_block(body)
        g.open()
        g.go_home()
        settle_steps = w.settle(cfg.resettle_max_s)
        t5 = time.perf_counter()
        tm["descend"] += t1 - t0
        tm["close"] += t2 - t1
        tm["lift"] += t3 - t2
        tm["hold"] += t4 - t3
        tm["settle"] += t5 - t4
        steps = down.steps + closed.steps + up.steps + hold_steps + settle_steps
        self.counts["pick_steps"] += steps
        for phase, n in (
            ("descend", down.steps),
            ("close", closed.steps),
            ("lift", up.steps),
            ("hold", hold_steps),
            ("settle", settle_steps),
        ):
            self.counts[f"{phase}_steps"] += n
        self.counts["frozen_blocks"] += frozen
        return {
            "success": bool(held),
            "lifted_types": [b.geometry.block_type for b in w.output_box[len(w.output_box) - len(held) :]],
            "tip_reached_m": tip_reached,
            "fingers_m": fingers.round(5).tolist(),
            "descend_blocked": not down.reached,
            "opening_closed_m": opening_closed,
            "steps": steps,
            "frozen_blocks": frozen,
        }

    def _held_blocks(self, bottoms: dict[int, float]) -> list[int]:
        """Blocks that rose with the gripper (by half the lift or more) and hang on it: touching a finger,
        or touching a block that does (two blocks pinched together are both carried off)."""
        w, cfg = self.world, self.config
        g = w.gripper
        assert g is not None
        risen = {b for b in w.blocks if w.block_bottom_z(b) > bottoms[b] + 0.5 * cfg.lift_m}
        held = {
            pt[2]
            for j in (JOINT_FINGER_LEFT, JOINT_FINGER_RIGHT)
            for pt in w.client.getContactPoints(bodyA=g.body, linkIndexA=j)
        } & risen
        frontier = set(held)
        while frontier:
            touching = {pt[2] for b in frontier for pt in w.client.getContactPoints(bodyA=b)} & risen
            frontier = touching - held
            held |= frontier
        return sorted(held)

    def home(self) -> None:
        g = self.world.gripper
        assert g is not None
        g.go_home()

    def stop(self) -> None:
        g = self.world.gripper
        assert g is not None
        g.stop()

    def status(self) -> dict[str, Any]:
        w = self._world
        return {
            "connected": w is not None,
            "kind": "sim",
            "seed": self.seed,
            "scene_index": None if w is None else w.scene_index,
            "blocks_left": None if w is None else len(w.blocks),
            "picks": self.picks,
            "successes": self.successes,
            "picks_in_scene": self.picks_in_scene,
            "faults": [],
        }
