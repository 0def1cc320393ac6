"""Scripted labellers for collecting data in the simulated cell (both are ``Observation -> Grasp``).

* ``HumanLikeOracle`` plays the paper's human labeller. It looks at the simulator's ground truth the way
  a person looks at the bin: it picks a block that is clearly visible and near the top, grasps it across
  its narrow side at its middle, and, like a person clicking on an image, is a few millimetres and a few
  degrees off. It does not check whether the fingers have room beside the block, so some of its grasps
  fail in clutter, as a person's do.
* ``ExploringPolicy`` plays the robot's own exploration: a random pixel on something (above the mean
  height of the graspable area, as the authors' exploring oracle masked pixels below the mean depth) and
  a random angle, or with ``mode='random'`` any graspable pixel.
"""

from __future__ import annotations

import math

import numpy as np

from grasping.geometry import AngleGrid
from grasping.sim.world import SimWorld
from grasping.types import Grasp, Observation

_WIDTH_ANGLES = np.linspace(0.0, math.pi, 90, endpoint=False)


def _world_of(source: object) -> SimWorld:
    world = getattr(source, "world", source)
    if not isinstance(world, SimWorld):
        raise ValueError(f"labeller: expected a SimCell or SimWorld, got {type(source).__name__}")
    return world


def _check_n_angles(n_angles: int) -> int:
    if isinstance(n_angles, bool) or not isinstance(n_angles, (int, np.integer)) or n_angles < 1:
        raise ValueError(f"labeller n_angles={n_angles!r}: must be an integer >= 1")
    return int(n_angles)


def _hull_area(points: np.ndarray) -> float:
    """Area of the 2D convex hull of (N, 2) points (monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 7)))
    if len(pts) < 3:
        return 0.0

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for pt in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], pt) <= 0:
            lower.pop()
        lower.append(pt)
    for pt in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], pt) <= 0:
            upper.pop()
        upper.append(pt)
    hull = np.array(lower[:-1] + upper[:-1])
    x, y = hull[:, 0], hull[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def grasp_axes(points_xy: np.ndarray) -> list[tuple[float, float, float, float]]:
    """Ways to grasp a block from above, narrowest first: (centre x, centre y, closing-axis yaw, width).

    The width is the block's horizontal extent along the closing axis, the centre the middle of its
    extents along and across that axis.
    """
    u = np.stack([np.cos(_WIDTH_ANGLES), np.sin(_WIDTH_ANGLES)], axis=1)  # (A, 2) closing axes
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)  # and the axes across them
    proj, across = points_xy @ u.T, points_xy @ v.T  # (N, A)
    p_hi, p_lo, a_hi, a_lo = proj.max(axis=0), proj.min(axis=0), across.max(axis=0), across.min(axis=0)
    widths = p_hi - p_lo
    centres = u * ((p_hi + p_lo) / 2)[:, None] + v * ((a_hi + a_lo) / 2)[:, None]
    return [
        (float(centres[k, 0]), float(centres[k, 1]), float(_WIDTH_ANGLES[k]), float(widths[k]))
        for k in np.argsort(widths, kind="stable")
    ]


def narrow_side(points_xy: np.ndarray) -> tuple[float, float, float, float]:
    """(centre x, centre y, closing-axis world yaw, width) of the narrowest horizontal extent of a block."""
    return grasp_axes(points_xy)[0]


def image_angle_of_yaw(yaw: float) -> float:
    """The image-convention grasp angle in [0, pi) whose closing axis has world yaw ``yaw``."""
    phi = math.atan2(-math.cos(yaw), math.sin(yaw)) % math.pi
    return 0.0 if phi > math.pi - 1e-12 else phi  # -0.0 rounding up to pi is the same grasp as 0


class HumanLikeOracle:
    """A person's grasp proposals, simulated from ground truth (see the module docstring)."""

    def __init__(
        self,
        source: object,
        *,
        rng: np.random.Generator,
        n_angles: int = 64,
        position_noise_m: float = 0.003,
        angle_noise_deg: float = 7.0,
        top_k: int = 3,
        min_exposure: float = 0.6,
        max_width_m: float = 0.075,
        room_tolerance_m: float = 0.004,
    ) -> None:
        self.world = _world_of(source)
        self.rng = rng
        self.grid = AngleGrid(_check_n_angles(n_angles))
        for name, v in (
            ("position_noise_m", position_noise_m),
            ("angle_noise_deg", angle_noise_deg),
            ("min_exposure", min_exposure),
            ("max_width_m", max_width_m),
            ("room_tolerance_m", room_tolerance_m),
        ):
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"HumanLikeOracle {name}={v!r}: must be a finite number >= 0")
        if top_k < 1:
            raise ValueError(f"HumanLikeOracle top_k={top_k!r}: must be at least 1")
        self.position_noise_m = position_noise_m
        self.angle_noise_rad = math.radians(angle_noise_deg)
        self.top_k = top_k
        self.min_exposure = min_exposure
        self.max_width_m = max_width_m
        self.room_tolerance_m = room_tolerance_m
        self.angle_search_step = 6  # of the 90 directions, narrowest first, try every 6th
        self._last: tuple[int, int, tuple[float, float, float]] | None = None
        self._given_up: set[tuple[int, int]] = set()

    def _fingers_have_room(self, obs: Observation, cx: float, cy: float, yaw: float, width: float, top: float) -> bool:
        """Whether the fingers could come down and close on the block without meeting anything on the way,
        judged from the heightmap as a person judges it by eye: nothing in the strips that the open fingers
        sweep, from full stroke in to the block's sides, may stand above the fingertips' depth."""
        cfg, ws = self.world.config, obs.workspace
        tip = max(top - cfg.grasp_depth_m, cfg.min_tip_height_m)
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-u[1], u[0]])
        along = np.arange(width / 2 + 0.004, cfg.stroke_m / 2 + cfg.pad_thickness_m, ws.res_m_per_px / 2)
        across = np.linspace(-cfg.pad_width_m / 2, cfg.pad_width_m / 2, 5)
        a, b = np.meshgrid(along, across, indexing="ij")
        pts = np.concatenate([side * a[..., None] * u + b[..., None] * v for side in (-1.0, 1.0)]).reshape(-1, 2)
        pts += np.array([cx, cy])
        res = ws.res_m_per_px
        rows = np.floor((pts[:, 0] - ws.x_min_m) / res).astype(int)
        cols = np.floor((pts[:, 1] - ws.y_min_m) / res).astype(int)
        inside = (rows >= 0) & (rows < ws.size_px) & (cols >= 0) & (cols < ws.size_px)
        if not inside.any():
            return True
        return float(obs.depth_m[rows[inside], cols[inside]].max()) <= tip + self.room_tolerance_m

    def _candidates(self, obs: Observation) -> list[tuple[bool, float, int, float, float, float]]:
        ws = obs.workspace
        seg = obs.info.get("segmentation")
        if seg is None:
            seg = self.world.render().segmentation
        mask = ws.graspable_mask()
        ids, counts = np.unique(seg[mask], return_counts=True)
        px_area = ws.res_m_per_px**2
        scene = self.world.scene_index
        found = []
        for body, n_px in zip(ids.tolist(), counts.tolist()):
            if body not in self.world.blocks or (scene, body) in self._given_up:
                continue
            hull = self.world.block_state(body).hull_world()
            axes = [a for a in grasp_axes(hull[:, :2]) if a[3] <= self.max_width_m]
            if not axes or not ws.in_graspable(*ws.metre_to_pixel(axes[0][0], axes[0][1])):
                continue
            exposure = n_px * px_area / max(_hull_area(hull[:, :2]), 1e-9)
            if exposure < self.min_exposure:
                continue
            top = float(hull[:, 2].max())
            # the narrow side first; if a neighbour is in the way, a person turns the grasp to where the
            # fingers fit (a cube or an upright cylinder can be taken from any side)
            cx, cy, yaw, width = axes[0]
            room = False
            for ax in axes[:: self.angle_search_step]:
                if self._fingers_have_room(obs, ax[0], ax[1], ax[2], ax[3], top):
                    cx, cy, yaw, width = ax
                    room = True
                    break
            found.append((room, top + 0.02 * min(exposure, 1.0), body, cx, cy, yaw))
        # a person goes for blocks on top whose sides are free, and only then for the rest
        found.sort(reverse=True)
        return found

    def _note_retry(self) -> None:
        """A block chosen last time that is still where it was: that grasp failed; a person tries another."""
        if self._last is None:
            return
        scene, body, pos = self._last
        if scene == self.world.scene_index and body in self.world.blocks:
            now = self.world.block_state(body).position
            if max(abs(a - b) for a, b in zip(now, pos)) < 0.02:
                self._given_up.add((scene, body))

    def __call__(self, obs: Observation) -> Grasp:
        ws = obs.workspace
        self._note_retry()
        found = self._candidates(obs)
        self._last = None
        if found:
            n_room = sum(1 for f in found if f[0])
            pool = min(self.top_k, n_room if n_room else len(found))
            _, _, body, cx, cy, yaw = found[int(self.rng.integers(pool))]
            self._last = (self.world.scene_index, body, self.world.block_state(body).position)
            cx += float(self.rng.normal(0.0, self.position_noise_m))
            cy += float(self.rng.normal(0.0, self.position_noise_m))
            phi = image_angle_of_yaw(yaw) + float(self.rng.normal(0.0, self.angle_noise_rad))
            row, col = ws.metre_to_pixel(cx, cy)
        else:
            # nothing clearly graspable: poke at the highest point, as a person would at a jumble
            depth = np.where(ws.graspable_mask(), obs.depth_m, -1.0)
            row, col = np.unravel_index(int(np.argmax(depth)), depth.shape)
            phi = float(self.rng.uniform(0.0, math.pi))
        m, n = ws.margin_px, ws.size_px
        row, col = int(np.clip(row, m, n - m - 1)), int(np.clip(col, m, n - m - 1))
        return Grasp(row=row, col=col, angle_index=self.grid.index(phi), n_angles=self.grid.n)


class ExploringPolicy:
    """Robot exploration: random grasps on (``heuristic``) or anywhere in (``random``) the graspable area."""

    MODES = ("heuristic", "random")

    def __init__(
        self, source: object | None = None, *, rng: np.random.Generator, n_angles: int = 64, mode: str = "heuristic"
    ) -> None:
        if mode not in self.MODES:
            raise ValueError(f"ExploringPolicy mode={mode!r}: allowed: {self.MODES}")
        self.rng = rng
        self.grid = AngleGrid(_check_n_angles(n_angles))
        self.mode = mode

    def __call__(self, obs: Observation) -> Grasp:
        ws = obs.workspace
        mask = ws.graspable_mask()
        if self.mode == "heuristic":
            region = obs.depth_m[mask]
            above = mask & (obs.depth_m > max(float(region.mean()), 0.002))
            if above.any():
                mask = above
        rows, cols = np.nonzero(mask)
        i = int(self.rng.integers(len(rows)))
        k = int(self.rng.integers(self.grid.n))
        return Grasp(row=int(rows[i]), col=int(cols[i]), angle_index=k, n_angles=self.grid.n)
