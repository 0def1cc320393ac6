"""Hand-eye calibration: the similarity fit of marker sightings and the procedure that collects them.

A marker rides on the tool at a known offset; the arm visits a grid of poses (``calibration_grid``), and
at each the camera finds the marker's pixel and depth (``checkerboard_detector``). Back-projecting gives
the marker in the camera frame, the arm's forward kinematics gives it in the base frame, and a
similarity fit (Umeyama) of the pairs gives the camera pose and a depth scale: because back-projection is
linear in depth, a sensor whose depth reads ``1/s`` too long scales every camera-frame point by ``1/s``,
so the scale of the fit is exactly the depth correction that ``rgbd_to_heightmap(depth_scale=...)``
applies. ``run_calibration`` collects, fits and writes the file of ``grasping.real.calibration``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Protocol

import cv2
import numpy as np

from grasping.real.calibration import MAX_RMS_M, Calibration, save_calibration
from grasping.real.heightmap import Intrinsics


@dataclass(frozen=True)
class MarkerObservation:
    """One marker sighting: where the camera saw it (unscaled depth) and where the arm put it."""

    point_cam: tuple[float, float, float]
    """Marker position in the camera frame from pixel and raw depth, metres."""
    point_base: tuple[float, float, float]
    """Marker position in the robot base frame from the arm's pose and the marker offset, metres."""


@dataclass(frozen=True)
class CalibrationFit:
    """The result of ``calibrate``: the calibration and how well each observation agrees with it."""

    calibration: Calibration
    residuals_m: tuple[float, ...]
    """Distance of each observation from the fit (outliers included), metres."""
    used: tuple[bool, ...]
    """Which observations the final fit used (False: rejected as outliers)."""


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``dst ~ s R src + t`` for (n, 3) point sets: returns (R, t, s)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1.0  # the best proper rotation, never a reflection
    r = u @ d @ vt
    s = float(np.trace(np.diag(sv) @ d) / (a**2).sum(axis=1).mean()) if with_scale else 1.0
    t = mu_d - s * r @ mu_s
    return r, t, s


def calibrate(
    observations: Sequence[MarkerObservation],
    *,
    outlier_m: float = 0.005,
    camera_serial: str = "",
    intrinsics: Intrinsics | None = None,
) -> CalibrationFit:
    """Fit the camera pose and depth scale to marker observations; one refit without outliers beyond ``outlier_m``."""
    if len(observations) < 6:
        raise ValueError(f"calibrate: {len(observations)} observations; at least 6 are needed (a grid of poses)")
    src = np.array([o.point_cam for o in observations], dtype=np.float64)
    dst = np.array([o.point_base for o in observations], dtype=np.float64)
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("calibrate: observations contain NaN or infinite coordinates")
    spread = np.linalg.svd(dst - dst.mean(axis=0), compute_uv=False) / math.sqrt(len(dst))
    if spread[1] < 0.01:
        raise ValueError(
            f"calibrate: the marker positions lie on a line (spread {spread.round(4).tolist()} m); "
            "use a grid of poses spanning at least 2 cm in two directions"
        )
    used = np.ones(len(src), dtype=bool)
    for _ in range(2):
        r, t, s = umeyama(src[used], dst[used])
        resid = np.linalg.norm(s * src @ r.T + t - dst, axis=1)
        keep = resid <= max(outlier_m, 3.0 * float(np.median(resid)))
        if (keep == used).all() or keep.sum() < 6:
            break
        used = keep
    r, t, s = umeyama(src[used], dst[used])
    resid = np.linalg.norm(s * src @ r.T + t - dst, axis=1)
    pose = np.eye(4)
    pose[:3, :3] = r
    pose[:3, 3] = t
    rms = float(np.sqrt((resid[used] ** 2).mean()))
    if rms > MAX_RMS_M:
        raise ValueError(
            f"calibrate: RMS residual {rms * 1000:.1f} mm exceeds {MAX_RMS_M * 1000:.0f} mm; "
            "check the marker offset, the detector and that the camera did not move"
        )
    cal = Calibration(
        cam_to_base=tuple(map(tuple, pose)),
        depth_scale=s,
        rms_residual_m=rms,
        n_observations=int(used.sum()),
        camera_serial=camera_serial,
        intrinsics=intrinsics,
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    return CalibrationFit(
        calibration=cal, residuals_m=tuple(float(x) for x in resid), used=tuple(bool(u) for u in used)
    )


# --------------------------------------------------------------------------------------------- procedure


class CalibrationRobot(Protocol):
    """What the procedure needs of an arm (``grasping.real.arm.UR5eArm`` is one)."""

    def move_to(self, pose: Sequence[float]) -> None: ...

    def tcp_pose(self) -> list[float]: ...


class CalibrationCamera(Protocol):
    """What the procedure needs of a camera (``grasping.real.camera.D415Camera`` is one)."""

    def capture(self) -> Any:
        """A frame with ``rgb`` (h, w, 3) uint8, ``depth_m`` (h, w) and ``intrinsics``."""
        ...


MarkerDetector = Callable[[np.ndarray], "tuple[float, float] | None"]
"""rgb image -> sub-pixel (u, v) of the marker's reference point, or None when it is not seen."""


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """UR pose (x, y, z, rx, ry, rz; axis-angle) -> 4x4 transform."""
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.asarray(pose[3:6], dtype=np.float64))[0]
    t[:3, 3] = pose[:3]
    return t


def collect_calibration(
    robot: CalibrationRobot,
    camera: CalibrationCamera,
    grid_poses: Sequence[Sequence[float]],
    marker_detector: MarkerDetector,
    *,
    marker_offset_tool: Sequence[float] = (0.0, 0.0, 0.0),
    settle_s: float = 0.5,
    depth_window_px: int = 5,
) -> list[MarkerObservation]:
    """Visit each pose, detect the marker, and pair its camera-frame and base-frame positions.

    Poses where the marker is not seen or has no depth are skipped (a grid always has a few at the edge
    of the view). The arm's reported pose, not the commanded one, gives the base-frame position.
    """
    offset = np.array([*marker_offset_tool, 1.0], dtype=np.float64)
    out: list[MarkerObservation] = []
    half = depth_window_px // 2
    for pose in grid_poses:
        robot.move_to(pose)
        if settle_s > 0:
            time.sleep(settle_s)  # let the arm stop swaying before the exposure
        frame = camera.capture()
        uv = marker_detector(frame.rgb)
        if uv is None:
            continue
        u, v = float(uv[0]), float(uv[1])
        ui, vi = int(round(u)), int(round(v))
        patch = np.asarray(frame.depth_m)[max(vi - half, 0) : vi + half + 1, max(ui - half, 0) : ui + half + 1]
        patch = patch[np.isfinite(patch) & (patch > 0)]
        if patch.size == 0:
            continue
        z = float(np.median(patch))
        intr: Intrinsics = frame.intrinsics
        p_cam = ((u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z)
        p_base = (pose_to_matrix(robot.tcp_pose()) @ offset)[:3]
        out.append(MarkerObservation(point_cam=p_cam, point_base=tuple(float(x) for x in p_base)))
    return out


def run_calibration(
    robot: CalibrationRobot,
    camera: CalibrationCamera,
    grid_poses: Sequence[Sequence[float]],
    marker_detector: MarkerDetector,
    *,
    path: str | os.PathLike[str],
    marker_offset_tool: Sequence[float] = (0.0, 0.0, 0.0),
    settle_s: float = 0.5,
    camera_serial: str = "",
) -> CalibrationFit:
    """The whole procedure: collect over the grid, fit, and write the file the cell loads at start."""
    observations = collect_calibration(
        robot, camera, grid_poses, marker_detector, marker_offset_tool=marker_offset_tool, settle_s=settle_s
    )
    intrinsics = getattr(camera, "intrinsics", None)
    fit = calibrate(
        observations,
        camera_serial=camera_serial or str(getattr(camera, "serial", "") or ""),
        intrinsics=intrinsics if isinstance(intrinsics, Intrinsics) else None,
    )
    save_calibration(fit.calibration, path)
    return fit


def calibration_grid(
    *,
    x_m: tuple[float, float],
    y_m: tuple[float, float],
    z_m: tuple[float, float],
    counts: tuple[int, int, int] = (4, 4, 3),
    rotvec: Sequence[float] = (math.pi, 0.0, 0.0),
) -> list[list[float]]:
    """A box grid of tool poses (the marker's travel), all at one orientation (default: tool pointing down)."""
    xs, ys, zs = (np.linspace(lo, hi, n) for (lo, hi), n in zip((x_m, y_m, z_m), counts))
    return [[float(x), float(y), float(z), *map(float, rotvec)] for z in zs for x in xs for y in ys]


def checkerboard_detector(inner_corners: tuple[int, int] = (3, 3)) -> MarkerDetector:
    """A detector for a small checkerboard with an odd inner-corner grid: its centre corner, sub-pixel."""
    if inner_corners[0] % 2 == 0 or inner_corners[1] % 2 == 0:
        raise ValueError(f"inner_corners={inner_corners}: both must be odd so that one corner is the centre")
    centre = (inner_corners[1] // 2) * inner_corners[0] + inner_corners[0] // 2

    def detect(rgb: np.ndarray) -> tuple[float, float] | None:
        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        # The classic detector plus sub-pixel refinement: as accurate here as the "SB" variant and ~50x faster.
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(gray, inner_corners, flags=flags)
        if not found:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
        u, v = corners.reshape(-1, 2)[centre]
        return float(u), float(v)

    return detect
