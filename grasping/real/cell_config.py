"""``RealCellConfig``: the real cell's layout and behaviour, as a frozen dataclass read from a JSON or YAML file.

The base frame is the robot's (metres): where the heightmap's pixel grid lies (``workspace_x_min_m``,
``workspace_y_min_m``; row -> x, col -> y as everywhere), the home and drop poses, the motion limits,
the reset sequence and the calibration file. Every field is checked at construction; ``from_file``
names the file and the field of a bad value. ``preset(name)`` sizes the heightmap to a scale.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from grasping.geometry import Workspace
from grasping.real.arm import MotionLimits, top_down_pose
from grasping.real.camera import CameraConfig
from grasping.real.gripper import URCAP_PORT
from grasping.real.reset import ResetSequence, two_box_reset

_PRESETS: dict[str, dict[str, Any]] = {"smoke": {"image_px": 64}, "cpu": {"image_px": 96}, "paper": {"image_px": 338}}


def _preset_fields(name: str) -> dict[str, Any]:
    from grasping.presets import base_scale

    base = base_scale(name)
    if base not in _PRESETS:
        raise ValueError(f"unknown RealCellConfig preset {name!r}; allowed: {sorted(_PRESETS)} and their variants")
    return dict(_PRESETS[base])


def _pose6(name: str, pose: Any) -> tuple[float, ...]:
    if not (
        isinstance(pose, (list, tuple))
        and len(pose) == 6
        and all(isinstance(v, (int, float)) and math.isfinite(v) for v in pose)
    ):
        raise ValueError(f"RealCellConfig.{name}={pose!r}: must be a UR pose of 6 finite numbers (x, y, z, rx, ry, rz)")
    return tuple(float(v) for v in pose)


@dataclass(frozen=True)
class RealCellConfig:
    """Layout and behaviour of the real cell (base frame, metres); the defaults describe one lab's layout."""

    image_px: int = 338
    """Heightmap side in pixels (paper: 338 for 45 cm; the released code used 1/748 m per pixel)."""
    workspace_x_min_m: float = 0.325
    """Base-frame x of the heightmap's top edge (row 0)."""
    workspace_y_min_m: float = -0.245
    """Base-frame y of the heightmap's left edge (col 0)."""
    workspace_side_m: float = 0.45
    """Side of the square workspace inside the left box (paper: 45 cm)."""
    margin_m: float = 0.06
    """Band along the workspace edges where no grasp is made, clear of the box walls (paper: 6 cm)."""
    table_z_m: float = 0.02
    """Base-frame z of the left box's floor: height 0 of the heightmap."""
    robot_host: str = ""
    """IP address or name of the UR controller (the gripper's URCap listens there too)."""
    gripper_port: int = URCAP_PORT
    """TCP port of the Robotiq URCap's socket."""
    calibration_path: str = "calibration.json"
    """Camera calibration file written by the hand-eye procedure (``grasping.real.hand_eye``)."""
    camera: CameraConfig = CameraConfig()
    """How the D415 streams."""
    limits: MotionLimits = MotionLimits(x_m=(0.25, 0.85), y_m=(-0.35, 0.50), z_m=(0.025, 0.50))
    """Where the TCP may go: covers the workspace, both boxes and home; nothing outside is ever sent."""
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    """Flange to the middle of the fingertips (the TCP all poses refer to); measure it on the mounted gripper."""
    home_pose: tuple[float, ...] = tuple(top_down_pose(0.30, 0.45, 0.40, 0.0))
    """Where the arm waits while the camera looks (out of its view)."""
    drop_pose: tuple[float, ...] = tuple(top_down_pose(0.55, 0.36, 0.35, 0.0))
    """Over the small box in the right-hand box, where held blocks are released."""
    gripper_yaw_offset_rad: float = 0.0
    """Angle of the fingers' closing axis in the tool's xy-plane, from tool x towards tool y."""
    approach_m: float = 0.10
    """Height above the grasp point where the straight descent starts and the lift ends."""
    grasp_depth_m: float = 0.01
    """How far below the 3x3 mean surface height the fingertips go."""
    min_tip_height_m: float = 0.005
    """Lowest fingertip height above the box floor."""
    descend_speed_m_s: float = 0.08
    """Speed of the descent and the lift."""
    grasp_speed: int = 255
    """Finger speed 0..255 when grasping."""
    grasp_force: int = 100
    """Finger force 0..255 when grasping (gentle on toy blocks)."""
    reset: ResetSequence = two_box_reset()
    """The scene reset sequence."""

    def __post_init__(self) -> None:
        if not isinstance(self.image_px, int) or not 8 <= self.image_px <= 1024:
            raise ValueError(f"RealCellConfig.image_px={self.image_px!r}: must be an integer in [8, 1024]")
        for name, lo, hi in (
            ("workspace_side_m", 0.05, 1.5),
            ("margin_m", 0.0, self.workspace_side_m / 2 - 0.01),
            ("approach_m", 0.02, 0.4),
            ("grasp_depth_m", 0.0, 0.05),
            ("min_tip_height_m", 0.0, 0.05),
            ("descend_speed_m_s", 0.005, self.limits.max_speed_m_s),
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"RealCellConfig.{name}={v!r}: must be a number in [{lo}, {hi}]")
        for name in ("workspace_x_min_m", "workspace_y_min_m", "table_z_m", "gripper_yaw_offset_rad"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"RealCellConfig.{name}={v!r}: must be a finite number")
        for name in ("home_pose", "drop_pose", "tcp_offset"):
            object.__setattr__(self, name, _pose6(name, getattr(self, name)))
        for name in ("grasp_speed", "grasp_force"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 0 <= v <= 255:
                raise ValueError(f"RealCellConfig.{name}={v!r}: must be an integer in [0, 255]")
        if not isinstance(self.gripper_port, int) or not 1 <= self.gripper_port <= 65535:
            raise ValueError(f"RealCellConfig.gripper_port={self.gripper_port!r}: must be a TCP port in [1, 65535]")

    @classmethod
    def preset(cls, name: str) -> RealCellConfig:
        """The cell at a named scale: only the heightmap resolution differs (a variant of a scale, such as
        ``cpu96``, overrides the simulated cell only, so the real cell is its base's)."""
        return cls(**_preset_fields(name))

    @property
    def workspace(self) -> Workspace:
        return Workspace(
            size_px=self.image_px,
            x_min_m=self.workspace_x_min_m,
            y_min_m=self.workspace_y_min_m,
            side_m=self.workspace_side_m,
            margin_m=self.margin_m,
        )

    @classmethod
    def from_file(cls, path: str | Path, *, scale: str | None = None) -> RealCellConfig:
        """JSON or YAML; ``calibration_path`` and a ``reset`` given as a file name are relative to this file."""
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a cell config must be a mapping of RealCellConfig fields")
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise ValueError(f"{path}: unknown field {k!r}; allowed: {sorted(known)}")
        kw: dict[str, Any] = _preset_fields(scale) if scale else {}
        try:
            for k, v in data.items():
                if k == "camera":
                    kw[k] = CameraConfig(**v)
                elif k == "limits":
                    kw[k] = MotionLimits.from_dict(v)
                elif k == "reset":
                    kw[k] = (
                        ResetSequence.from_file(path.parent / v)
                        if isinstance(v, str)
                        else ResetSequence.from_dict(v, source=f"{path}: reset")
                    )
                elif k == "calibration_path":
                    kw[k] = str((path.parent / v).resolve())
                elif k in ("home_pose", "drop_pose", "tcp_offset") and isinstance(v, list):
                    kw[k] = tuple(v)
                else:
                    kw[k] = v
            return cls(**kw)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from None
