"""RGB-D image -> top-down heightmap of the workspace (the real cell's half of ``Observation``).

Steps: back-project every valid depth pixel with the pinhole intrinsics, move the points into the robot
base frame with the calibrated camera pose, bin them into the workspace's pixel grid (row -> x,
col -> y, pixel centres as in ``grasping.geometry``) keeping the highest point per pixel, then fill the
pixels no point landed in.

Hole filling differs from the released code (which left holes at 0) on purpose: a hole next to a tall
object is almost always its occlusion shadow, i.e. a patch of the *lower* surface behind it that the
camera cannot see. Each connected hole therefore takes the lowest height found on its border. A hole
inside a flat top (a missing depth return) is bordered by that top only and gets its height; a shadow
between a block and the table gets the table. Filling with the nearest or mean neighbour instead would
smear every block outwards by its shadow, which a grasp network reads as a wider object. The rule's
limit: one shadow that spans two lower surfaces (a stacked block's shadow spilling over the edge of the
block below onto the table) takes the lower of the two throughout; what the camera cannot see stays a
guess, and this guess errs towards "empty", which sends no gripper into an unseen object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from grasping.geometry import Workspace


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a (colour-aligned) depth image; pixel (u, v) has its centre at (u, v)."""

    width: int
    """Image width in pixels (D415 colour stream here: 1280)."""
    height: int
    """Image height in pixels (D415 colour stream here: 720)."""
    fx: float
    """Focal length along u (columns), pixels."""
    fy: float
    """Focal length along v (rows), pixels."""
    cx: float
    """Principal point u, pixels."""
    cy: float
    """Principal point v, pixels."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or not 1 <= v <= 10000:
                raise ValueError(f"Intrinsics.{name}={v!r}: must be an integer in [1, 10000]")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ValueError(f"Intrinsics.{name}={v!r}: must be a positive finite number of pixels")
        for name, hi in (("cx", self.width), ("cy", self.height)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not -0.5 <= v <= hi - 0.5:
                raise ValueError(f"Intrinsics.{name}={v!r}: must lie inside the image, in [-0.5, {hi - 0.5}]")

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float | int]:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


def back_project(depth_m: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(h, w) depth along the optical axis -> (h, w, 3) points in the camera frame (x right, y down, z ahead)."""
    h, w = depth_m.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    z = depth_m.astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=-1)


def project(points_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64)
    return np.stack(
        [p[..., 0] / p[..., 2] * intrinsics.fx + intrinsics.cx, p[..., 1] / p[..., 2] * intrinsics.fy + intrinsics.cy],
        axis=-1,
    )


def check_pose(pose: np.ndarray, *, name: str = "cam_to_base") -> np.ndarray:
    """Return ``pose`` as a float64 4x4 rigid transform, or raise naming what is wrong with it."""
    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name}: must be a 4x4 matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: contains NaN or infinite entries")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    ortho_err = float(np.abs(r.T @ r - np.eye(3)).max())
    if ortho_err > 1e-5:
        raise ValueError(f"{name}: rotation block is not orthonormal (max |R^T R - I| = {ortho_err:.2e}, allowed 1e-5)")
    if np.linalg.det(r) < 0:
        raise ValueError(f"{name}: rotation block is a reflection (det < 0)")
    return t


def rgbd_to_heightmap(
    depth_m: np.ndarray,
    rgb: np.ndarray | None,
    *,
    intrinsics: Intrinsics,
    cam_to_base: np.ndarray,
    workspace: Workspace,
    depth_scale: float = 1.0,
    table_z_m: float,
    fill_holes: bool = True,
    min_height_m: float = 0.002,
    max_height_m: float = 0.30,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Orthographic top-down heightmap (float32 metres above the table) and its colour heightmap.

    ``depth_m`` is the raw depth in metres (0 or NaN where the sensor has no return), aligned to ``rgb``;
    ``depth_scale`` multiplies it first (the calibrated correction of the sensor's scale). Heights below
    ``min_height_m`` become 0 (the table; the released code used 2 mm), points above ``max_height_m`` are
    dropped (the arm or dust close to the lens). The result never holds NaN.
    """
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m: must be a 2-D (h, w) array, got shape {depth.shape}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth_m: shape {depth.shape} does not match the intrinsics' {(intrinsics.height, intrinsics.width)}"
        )
    if rgb is not None and (rgb.shape[:2] != depth.shape or rgb.ndim != 3 or rgb.shape[2] != 3):
        raise ValueError(f"rgb: must be (h, w, 3) aligned with depth {depth.shape}, got {rgb.shape}")
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale={depth_scale!r}: must be a positive finite number")
    pose = check_pose(cam_to_base)

    z = depth.astype(np.float64) * depth_scale
    valid = np.isfinite(z) & (z > 0)
    pts = back_project(np.where(valid, z, 0.0), intrinsics)[valid]
    pts = pts @ pose[:3, :3].T + pose[:3, 3]

    res = workspace.res_m_per_px
    n = workspace.size_px
    rows = np.floor((pts[:, 0] - workspace.x_min_m) / res).astype(np.int64)
    cols = np.floor((pts[:, 1] - workspace.y_min_m) / res).astype(np.int64)
    height = pts[:, 2] - table_z_m
    keep = (rows >= 0) & (rows < n) & (cols >= 0) & (cols < n) & (height <= max_height_m)
    flat = rows[keep] * n + cols[keep]
    height = height[keep]
    colours = rgb.reshape(-1, 3)[valid.reshape(-1)][keep] if rgb is not None else None

    # Highest point per pixel (an unbuffered maximum, so repeated pixels all count), then the colour of
    # a point that reached that maximum.
    top = np.full(n * n, -np.inf)
    np.maximum.at(top, flat, height)
    hmap = np.where(np.isfinite(top), top, np.nan).reshape(n, n)
    cmap = None
    if colours is not None:
        winners = height == top[flat]
        cmap = np.zeros((n * n, 3), dtype=np.uint8)
        cmap[flat[winners]] = colours[winners]
        cmap = cmap.reshape(n, n, 3)

    holes = np.isnan(hmap)
    if fill_holes and holes.any():
        hmap, cmap = _fill_holes(hmap, cmap, holes)
    hmap = np.nan_to_num(hmap, nan=0.0)
    hmap[hmap < min_height_m] = 0.0
    return hmap.astype(np.float32), cmap


def _fill_holes(hmap: np.ndarray, cmap: np.ndarray | None, holes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Give every connected hole the lowest height on its border (see the module docstring)."""
    n_labels, labels = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    # Min filter over the 8 neighbours, holes counting as +inf: for each hole pixel, the lowest known
    # height touching it (inf for interior hole pixels).
    known = np.where(holes, np.inf, hmap).astype(np.float32)
    neighbour_min = cv2.erode(known, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    edge = holes & np.isfinite(neighbour_min)
    lowest = np.full(n_labels, np.inf)
    np.minimum.at(lowest, labels[edge], neighbour_min[edge].astype(np.float64))
    lowest[~np.isfinite(lowest)] = 0.0  # a hole with no known border (an empty capture) is the table
    out = hmap.copy()
    out[holes] = lowest[labels[holes]]
    if cmap is not None:
        cmap = cv2.inpaint(cmap, holes.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    return out, cmap
