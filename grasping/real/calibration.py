"""Camera-to-robot calibration: the file the real cell loads, the fit, and the procedure that collects it.

Hand-eye set-up: a marker rides on the tool at a known offset; the arm visits a grid of poses, and at
each the camera finds the marker's pixel and depth. Back-projecting gives the marker in the camera
frame, the arm's forward kinematics gives it in the base frame, and a similarity fit (Umeyama) of the
pairs gives the camera pose and a depth scale: because back-projection is linear in depth, a sensor
whose depth reads ``1/s`` too long scales every camera-frame point by ``1/s``, so the scale of the fit
is exactly the depth correction that ``rgbd_to_heightmap(depth_scale=...)`` applies.

The file is JSON and validated when loaded, field by field, so a corrupt calibration stops the cell at
start-up (naming file and field) instead of sending the arm to a wrong place at the first pick.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from grasping.real.heightmap import Intrinsics, check_pose

FORMAT = "grasping-student/camera-calibration"
VERSION = 1
DEPTH_SCALE_RANGE = (0.8, 1.25)
MAX_RMS_M = 0.005


class InvalidCalibrationField(ValueError):
    """A ``Calibration`` field is out of range; ``field`` names it (the loader adds the file)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"Calibration.{field}: {message}")


class CalibrationError(ValueError):
    """A calibration file is unusable; names the file and the field."""

    def __init__(self, *, file: str | os.PathLike[str], field: str, message: str) -> None:
        self.file = str(file)
        self.field = field
        self.message = message
        super().__init__(f"{self.file}: field {field!r}: {message}")

    def __reduce__(self) -> tuple[Any, ...]:
        # keyword-only arguments: pickled by hand, so the error crosses from the cell's process intact
        return (_calibration_error, (self.file, self.field, self.message))


def _calibration_error(file: str, field: str, message: str) -> CalibrationError:
    return CalibrationError(file=file, field=field, message=message)


@dataclass(frozen=True)
class Calibration:
    """The calibrated pose of the camera in the robot base frame, and the depth correction."""

    cam_to_base: tuple[tuple[float, ...], ...]
    """4x4 rigid transform taking camera-frame points (x right, y down, z ahead, metres) to the base frame."""
    depth_scale: float = 1.0
    """Factor the raw depth is multiplied by before back-projection, in [0.8, 1.25]."""
    rms_residual_m: float = 0.0
    """RMS distance between fitted and measured marker positions, metres; at most 5 mm."""
    n_observations: int = 0
    """How many marker observations the fit used."""
    camera_serial: str = ""
    """Serial number of the camera that was calibrated (empty when unknown)."""
    intrinsics: Intrinsics | None = None
    """The camera's intrinsics at calibration time, for a check that the same stream is used."""
    created_utc: str = ""
    """When the calibration was made, ISO 8601 UTC."""

    def __post_init__(self) -> None:
        try:
            pose = check_pose(np.asarray(self.cam_to_base, dtype=np.float64), name="cam_to_base")
        except (TypeError, ValueError) as exc:
            raise InvalidCalibrationField("cam_to_base", str(exc).removeprefix("cam_to_base: ")) from None
        object.__setattr__(self, "cam_to_base", tuple(tuple(float(v) for v in row) for row in pose))
        lo, hi = DEPTH_SCALE_RANGE
        if not _is_number(self.depth_scale) or not lo <= self.depth_scale <= hi:
            raise InvalidCalibrationField("depth_scale", f"{self.depth_scale!r} must be a number in [{lo}, {hi}]")
        if not _is_number(self.rms_residual_m) or not 0 <= self.rms_residual_m <= MAX_RMS_M:
            raise InvalidCalibrationField(
                "rms_residual_m",
                f"{self.rms_residual_m!r} must be in [0, {MAX_RMS_M}] (a worse fit means a bad calibration; redo it)",
            )
        if not isinstance(self.n_observations, int) or isinstance(self.n_observations, bool) or self.n_observations < 0:
            raise InvalidCalibrationField("n_observations", f"{self.n_observations!r} must be a non-negative integer")
        if not isinstance(self.camera_serial, str):
            raise InvalidCalibrationField("camera_serial", f"{self.camera_serial!r} must be a string")
        if not isinstance(self.created_utc, str):
            raise InvalidCalibrationField("created_utc", f"{self.created_utc!r} must be an ISO 8601 string")
        if self.intrinsics is not None and not isinstance(self.intrinsics, Intrinsics):
            raise InvalidCalibrationField("intrinsics", f"{self.intrinsics!r} must be an Intrinsics or None")

    @property
    def pose(self) -> np.ndarray:
        """``cam_to_base`` as a 4x4 float64 array."""
        return np.array(self.cam_to_base, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "cam_to_base": [list(row) for row in self.cam_to_base],
            "depth_scale": self.depth_scale,
            "rms_residual_m": self.rms_residual_m,
            "n_observations": self.n_observations,
            "camera_serial": self.camera_serial,
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics else None,
            "created_utc": self.created_utc,
        }


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


_FIELDS = {
    "format",
    "version",
    "cam_to_base",
    "depth_scale",
    "rms_residual_m",
    "n_observations",
    "camera_serial",
    "intrinsics",
    "created_utc",
}


def save_calibration(calibration: Calibration, path: str | os.PathLike[str]) -> Path:
    """Write the calibration as JSON, atomically (a crash never leaves half a file for the cell to load)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(calibration.to_dict(), indent=2) + "\n")
    os.replace(tmp, path)
    return path


def load_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read and validate a calibration file; any defect raises ``CalibrationError`` naming file and field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(file=path, field="<file>", message=f"cannot be read: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            file=path, field="<file>", message=f"is not valid JSON (line {exc.lineno}: {exc.msg})"
        ) from None
    if not isinstance(data, dict):
        raise CalibrationError(file=path, field="<file>", message="must hold a JSON object")
    for name in sorted(set(data) - _FIELDS):
        raise CalibrationError(file=path, field=name, message=f"unknown field; allowed: {sorted(_FIELDS)}")
    if data.get("format") != FORMAT:
        raise CalibrationError(file=path, field="format", message=f"is {data.get('format')!r}, must be {FORMAT!r}")
    if data.get("version") != VERSION:
        raise CalibrationError(
            file=path, field="version", message=f"is {data.get('version')!r}, this code reads {VERSION}"
        )
    if "cam_to_base" not in data:
        raise CalibrationError(file=path, field="cam_to_base", message="is missing")
    m = data["cam_to_base"]
    if not (
        isinstance(m, list)
        and len(m) == 4
        and all(isinstance(r, list) and len(r) == 4 for r in m)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in m for v in r)
    ):
        raise CalibrationError(file=path, field="cam_to_base", message="must be a 4x4 list of numbers")
    intr = data.get("intrinsics")
    if intr is not None:
        if not isinstance(intr, dict):
            raise CalibrationError(file=path, field="intrinsics", message=f"must be an object, got {intr!r}")
        try:
            intr = Intrinsics(**intr)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(file=path, field="intrinsics", message=str(exc)) from None
    kwargs = {
        k: data[k]
        for k in ("depth_scale", "rms_residual_m", "n_observations", "camera_serial", "created_utc")
        if k in data
    }
    try:
        return Calibration(cam_to_base=tuple(tuple(r) for r in m), intrinsics=intr, **kwargs)
    except InvalidCalibrationField as exc:
        raise CalibrationError(file=path, field=exc.field, message=str(exc).split(": ", 1)[1]) from None


# ----------------------------------------------------------------------------------------------- fitting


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
