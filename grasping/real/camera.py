"""Intel RealSense D415 through pyrealsense2: colour and depth at 1280x720, depth aligned to colour.

pyrealsense2 is imported in ``start()``, never at module level. Intrinsics come from the device (the
colour stream's, since depth is aligned to it), so the heightmap never relies on a hand-typed matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from grasping.real.drivers import import_driver
from grasping.real.faults import CellFault, FaultKind
from grasping.real.heightmap import Intrinsics


@dataclass(frozen=True)
class Frame:
    """One capture: colour, depth aligned to it, and the intrinsics of both."""

    rgb: np.ndarray
    """uint8 (h, w, 3)."""
    depth_m: np.ndarray
    """float32 (h, w) depth along the optical axis in metres; 0 where the sensor has no return."""
    intrinsics: Intrinsics
    timestamp_ms: float = 0.0
    """Device timestamp of the colour frame."""


@dataclass(frozen=True)
class CameraConfig:
    """How the D415 streams."""

    width: int = 1280
    """Stream width in pixels (paper: 1280x720)."""
    height: int = 720
    """Stream height in pixels."""
    fps: int = 15
    """Frame rate; the cell captures still scenes, so a low rate (1280x720 depth allows 6, 15 or 30) is enough."""
    serial: str = ""
    """Serial number of the camera to open (empty: the only one connected)."""
    warmup_frames: int = 30
    """Frames dropped after start while auto-exposure settles."""
    average_frames: int = 5
    """Depth frames combined per capture (per-pixel median of valid returns) to cut depth noise."""
    timeout_ms: int = 2000
    """How long to wait for a frame before declaring a camera fault."""

    def __post_init__(self) -> None:
        if (self.width, self.height) not in {(1280, 720), (848, 480), (640, 480), (640, 360), (424, 240)}:
            raise ValueError(
                f"CameraConfig.width x height={self.width}x{self.height}: not a D415 depth mode; "
                "allowed 1280x720, 848x480, 640x480, 640x360, 424x240"
            )
        if self.fps not in (6, 15, 30, 60, 90):
            raise ValueError(f"CameraConfig.fps={self.fps}: must be one of 6, 15, 30, 60, 90")
        if not 0 <= self.warmup_frames <= 300:
            raise ValueError(f"CameraConfig.warmup_frames={self.warmup_frames}: must be in [0, 300]")
        if not 1 <= self.average_frames <= 30:
            raise ValueError(f"CameraConfig.average_frames={self.average_frames}: must be in [1, 30]")


class D415Camera:
    """``with D415Camera(CameraConfig()) as cam: frame = cam.capture()``."""

    def __init__(self, config: CameraConfig | None = None) -> None:
        self.config = config or CameraConfig()
        self._rs: Any = None
        self._pipeline: Any = None
        self._align: Any = None
        self._depth_unit_m = 0.001
        self._intrinsics: Intrinsics | None = None
        self.serial = self.config.serial

    def start(self) -> D415Camera:
        if self._pipeline is not None:
            return self
        rs = import_driver("pyrealsense2", package="pyrealsense2", purpose="the D415 camera")
        cfg = self.config
        rs_config = rs.config()
        if cfg.serial:
            rs_config.enable_device(cfg.serial)
        rs_config.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        rs_config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(rs_config)
        except RuntimeError as exc:
            raise CellFault(
                FaultKind.CAMERA, f"cannot start the D415 ({cfg.width}x{cfg.height}@{cfg.fps}): {exc}"
            ) from None
        device = profile.get_device()
        self.serial = device.get_info(rs.camera_info.serial_number)
        self._depth_unit_m = float(device.first_depth_sensor().get_depth_scale())
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = Intrinsics(
            width=colour.width, height=colour.height, fx=colour.fx, fy=colour.fy, cx=colour.ppx, cy=colour.ppy
        )
        self._rs, self._pipeline, self._align = rs, pipeline, rs.align(rs.stream.color)
        for _ in range(cfg.warmup_frames):
            self._wait()
        return self

    def stop(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None

    def __enter__(self) -> D415Camera:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise CellFault(FaultKind.CAMERA, "the camera is not started (call start() first)")
        return self._intrinsics

    def _wait(self) -> Any:
        try:
            return self._pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise CellFault(
                FaultKind.CAMERA, f"no frame from the D415 within {self.config.timeout_ms} ms: {exc}"
            ) from None

    def capture(self) -> Frame:
        """Colour plus the median of ``average_frames`` aligned depth frames (0 where no frame had a return)."""
        if self._pipeline is None:
            raise CellFault(FaultKind.CAMERA, "the camera is not started (call start() first)")
        depths, rgb, stamp = [], None, 0.0
        for _ in range(self.config.average_frames):
            frames = self._align.process(self._wait())
            depth, colour = frames.get_depth_frame(), frames.get_color_frame()
            if not depth or not colour:
                raise CellFault(FaultKind.CAMERA, "the D415 delivered a frame set without depth or colour")
            depths.append(np.asanyarray(depth.get_data()).astype(np.float32) * self._depth_unit_m)
            rgb = np.asanyarray(colour.get_data()).copy()
            stamp = float(colour.get_timestamp())
        return Frame(rgb=rgb, depth_m=median_depth(depths), intrinsics=self.intrinsics, timestamp_ms=stamp)

    def status(self) -> dict[str, Any]:
        return {"streaming": self._pipeline is not None, "serial": self.serial}


def median_depth(frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median over the frames' valid (> 0) returns; 0 where none is valid."""
    stack = np.stack(frames).astype(np.float32)
    stack[stack <= 0] = np.nan
    valid = np.isfinite(stack).any(axis=0)
    out = np.zeros(stack.shape[1:], dtype=np.float32)
    if valid.any():
        out[valid] = np.nanmedian(stack[:, valid], axis=0)
    return out
