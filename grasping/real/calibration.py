"""Camera-to-robot calibration: the file the real cell loads.

The file is JSON (the camera pose in the robot base frame, the intrinsics, the depth scale and how well
the fit agreed) and validated when loaded, field by field, so a corrupt calibration stops the cell at
start-up (naming file and field) instead of sending the arm to a wrong place at the first pick. The fit
and the procedure that make it are ``grasping.real.hand_eye``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
