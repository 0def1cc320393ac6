"""Training augmentation: rotation by a grid angle, translation that keeps the grasp inside, depth noise.

Geometry follows ``grasping.geometry``: turning the image counter-clockwise (as displayed, row axis down) by
grid angle ``j`` (``j*pi/n``) about the image centre maps grasp angle index ``k`` to ``(k + j) mod n`` and moves
the grasp pixel with the image. Resampling is nearest-neighbour (as in the released code), so depths stay
real measurements; uncovered pixels become 0 (the table). Quarter turns and integer shifts are exact.

The random draw matches the released code: a rotation index and an integer shift (each coordinate uniform in
``[-max_shift, max_shift]``) are drawn together and redrawn until the grasp lands inside the image; then
Gaussian noise is added to the depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import cv2
import numpy as np

_MAX_DRAWS = 1000


class GraspImage(NamedTuple):
    """A heightmap with its grasp label, as the augmentation functions return it."""

    depth: np.ndarray
    row: int
    col: int
    angle_index: int


@dataclass(frozen=True)
class AugmentConfig:
    """How training samples are augmented."""

    rotate: bool = True
    """Turn each sample by a random grid angle (grasp pixel and angle index turned alike)."""
    full_turn: bool = False
    """Draw the turn from [0, 2*pi) instead of the released code's [0, pi) (a half turn maps a grasp to itself)."""
    max_shift_fraction: float = 200 / 338
    """Largest shift per axis as a fraction of the image side (released code: 200 px at 338 px)."""
    depth_noise_sigma_m: float = 0.01
    """Std of the Gaussian noise added to every depth pixel, metres. The released code added 0.01 to its depth
    channel, which was in metres too (it set depths below 0.002 to the table, "2 mm", and its depth mean was
    2.1e-4 m, std 1.7e-3 m over mostly-empty bins); 0 turns noise off."""

    def __post_init__(self) -> None:
        for name in ("rotate", "full_turn"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"AugmentConfig.{name}={getattr(self, name)!r}: must be True or False")
        if not (isinstance(self.max_shift_fraction, (int, float)) and 0 <= self.max_shift_fraction <= 1):
            raise ValueError(f"AugmentConfig.max_shift_fraction={self.max_shift_fraction!r}: must be in [0, 1]")
        if not (isinstance(self.depth_noise_sigma_m, (int, float)) and 0 <= self.depth_noise_sigma_m <= 0.1):
            raise ValueError(
                f"AugmentConfig.depth_noise_sigma_m={self.depth_noise_sigma_m!r}: must be in [0, 0.1] metres"
            )

    @classmethod
    def preset(cls, name: str) -> AugmentConfig:
        """``paper``: the released code's augmentation; ``cpu`` the same (it costs a few ms per sample at any
        scale); ``smoke``: the same geometry with a smaller shift, so tiny test images keep their content."""
        presets = {"smoke": cls(max_shift_fraction=0.25), "cpu": cls(), "paper": cls()}
        if name not in presets:
            raise ValueError(f"AugmentConfig.preset: unknown name {name!r}; allowed: {', '.join(presets)}")
        return presets[name]

    def as_dict(self) -> dict[str, object]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _cos_sin(steps: int, n_angles: int) -> tuple[float, float]:
    theta = steps * math.pi / n_angles
    c, s = math.cos(theta), math.sin(theta)
    # Snap the exact values of quarter turns so that they permute pixels exactly.
    c, s = (round(c) if abs(c - round(c)) < 1e-12 else c), (round(s) if abs(s - round(s)) < 1e-12 else s)
    return c, s


def _moved_pixel(
    row: int, col: int, shape: tuple[int, int], cos_sin: tuple[float, float], shift: tuple[int, int]
) -> tuple[int, int]:
    c, s = cos_sin
    cr, cc = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    dr, dc = row - cr, col - cc
    # Counter-clockwise as displayed: (dr, dc) -> (dr cos - dc sin, dc cos + dr sin).
    r2 = cr + dr * c - dc * s + shift[0]
    c2 = cc + dc * c + dr * s + shift[1]
    return int(math.floor(r2 + 0.5)), int(math.floor(c2 + 0.5))


def rigid_transform(
    depth: np.ndarray,
    row: int,
    col: int,
    angle_index: int,
    n_angles: int,
    *,
    steps: int,
    shift: tuple[int, int] = (0, 0),
) -> GraspImage:
    """Turn ``depth`` counter-clockwise by ``steps`` grid angles about its centre, then shift it by ``shift``
    (rows, cols) pixels; the grasp moves alike (its pixel may land outside the image: the caller decides)."""
    if depth.ndim != 2:
        raise ValueError(f"rigid_transform: depth of shape {depth.shape}: must be (H, W)")
    if not 0 <= angle_index < n_angles:
        raise ValueError(f"rigid_transform: angle_index={angle_index}: must be in [0, {n_angles - 1}]")
    h, w = depth.shape
    sr, sc = int(shift[0]), int(shift[1])
    cos_sin = _cos_sin(steps, n_angles)
    new_row, new_col = _moved_pixel(row, col, (h, w), cos_sin, (sr, sc))
    new_angle = (angle_index + steps) % n_angles
    if cos_sin == (1, 0):
        out = np.zeros_like(depth)
        dst_r, src_r = slice(max(sr, 0), h + min(sr, 0)), slice(max(-sr, 0), h + min(-sr, 0))
        dst_c, src_c = slice(max(sc, 0), w + min(sc, 0)), slice(max(-sc, 0), w + min(-sc, 0))
        if abs(sr) < h and abs(sc) < w:
            out[dst_r, dst_c] = depth[src_r, src_c]
        return GraspImage(out, new_row, new_col, new_angle)
    c, s = cos_sin
    cr, cc = (h - 1) / 2, (w - 1) / 2
    # Inverse map in OpenCV's (x = col, y = row) order: for each destination pixel, the source pixel it shows
    # (the forward map of _moved_pixel, inverted). cv2's nearest rounds to the nearest source pixel.
    inverse = np.array([[c, -s, -c * (cc + sc) + s * (cr + sr) + cc], [s, c, -s * (cc + sc) - c * (cr + sr) + cr]])
    out = cv2.warpAffine(
        np.ascontiguousarray(depth, dtype=np.float32),
        inverse,
        (w, h),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    return GraspImage(out, new_row, new_col, new_angle)


def rotate(depth: np.ndarray, row: int, col: int, angle_index: int, n_angles: int, *, steps: int) -> GraspImage:
    """Turn counter-clockwise by ``steps * pi / n_angles`` about the image centre (angle index + steps)."""
    return rigid_transform(depth, row, col, angle_index, n_angles, steps=steps)


def translate(
    depth: np.ndarray, row: int, col: int, angle_index: int, n_angles: int, *, shift: tuple[int, int]
) -> GraspImage:
    """Shift by whole pixels (rows, cols), filling with the table (0); the angle is unchanged."""
    return rigid_transform(depth, row, col, angle_index, n_angles, steps=0, shift=shift)


def add_depth_noise(depth: np.ndarray, *, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """``depth`` plus i.i.d. Gaussian noise of std ``sigma_m`` metres (a new array; not clipped at 0)."""
    if sigma_m == 0:
        return depth.copy()
    return depth + rng.standard_normal(depth.shape, dtype=np.float32) * np.float32(sigma_m)


def draw_rigid(
    shape: tuple[int, int], row: int, col: int, n_angles: int, *, config: AugmentConfig, rng: np.random.Generator
) -> tuple[int, tuple[int, int]]:
    """A random (steps, shift) that keeps the grasp pixel inside the image, drawn as the released code did."""
    h, w = shape
    max_shift = int(round(config.max_shift_fraction * max(h, w)))
    turns = 2 * n_angles if config.full_turn else n_angles
    for _ in range(_MAX_DRAWS):
        steps = int(rng.integers(turns)) if config.rotate else 0
        shift = (int(rng.integers(-max_shift, max_shift + 1)), int(rng.integers(-max_shift, max_shift + 1)))
        r, c = _moved_pixel(row, col, shape, _cos_sin(steps, n_angles), shift)
        if 0 <= r < h and 0 <= c < w:
            return steps, shift
    return 0, (0, 0)  # unreachable in practice: the unshifted, unturned grasp is always inside


def augment(
    depth: np.ndarray,
    row: int,
    col: int,
    angle_index: int,
    n_angles: int,
    *,
    config: AugmentConfig,
    rng: np.random.Generator,
) -> GraspImage:
    """One random augmentation of a labelled heightmap (turn + shift in one resampling, then noise)."""
    if not (0 <= row < depth.shape[0] and 0 <= col < depth.shape[1]):
        raise ValueError(f"augment: grasp pixel ({row}, {col}) outside the {depth.shape} image")
    steps, shift = draw_rigid(depth.shape, row, col, n_angles, config=config, rng=rng)
    out = rigid_transform(depth, row, col, angle_index, n_angles, steps=steps, shift=shift)
    return out._replace(depth=add_depth_noise(out.depth, sigma_m=config.depth_noise_sigma_m, rng=rng))
