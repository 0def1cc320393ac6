"""URDF files of the simulated gripper and bin, generated from the config into a cache directory.

The gripper follows the paper: five virtual prismatic joints (x, y, z and the two fingers) and one
revolute joint (yaw), on a fixed base. Its geometry is close to a Robotiq 2F-85: 85 mm stroke, 22 mm
wide pads. The z joint's value is the height of the fingertips above the table, so a grasp height is a
joint target with no offsets to remember. Files are named by a hash of their content, so processes
sharing the cache never see a half-written file nor a stale one.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from grasping.sim.config import BIN_CLEARANCE_M, SimConfig

JOINT_X, JOINT_Y, JOINT_Z, JOINT_YAW, JOINT_FINGER_LEFT, JOINT_FINGER_RIGHT = range(6)
"""Joint (and child link) indices of the gripper, in URDF order."""

PALM_HEIGHT_M = 0.04
PALM_DEPTH_M = 0.05
FINGER_MASS_KG = 0.04


def cache_dir() -> Path:
    """Where generated assets live: ``$GRASPING_SIM_ASSETS`` or a folder under the system temp dir."""
    root = os.environ.get("GRASPING_SIM_ASSETS")
    path = Path(root) if root else Path(tempfile.gettempdir()) / "grasping-sim-assets"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _box_inertia(mass: float, sx: float, sy: float, sz: float) -> str:
    ixx, iyy, izz = (mass / 12 * (b * b + c * c) for b, c in ((sy, sz), (sx, sz), (sx, sy)))
    return f'<inertia ixx="{ixx:.3e}" iyy="{iyy:.3e}" izz="{izz:.3e}" ixy="0" ixz="0" iyz="0"/>'


def _link(
    name: str,
    mass: float,
    box: tuple[float, float, float] | None,
    origin: tuple[float, float, float],
    rgba: str = "0.3 0.3 0.32 1",
) -> str:
    size = box or (0.01, 0.01, 0.01)
    xyz = " ".join(f"{v:.5f}" for v in origin)
    inertial = f'<inertial><origin xyz="{xyz}"/><mass value="{mass}"/>{_box_inertia(mass, *size)}</inertial>'
    if box is None:
        return f'<link name="{name}">{inertial}</link>'
    geom = f'<geometry><box size="{size[0]:.5f} {size[1]:.5f} {size[2]:.5f}"/></geometry>'
    return (
        f'<link name="{name}">{inertial}'
        f'<visual><origin xyz="{xyz}"/>{geom}<material name="{name}_m"><color rgba="{rgba}"/></material></visual>'
        f'<collision><origin xyz="{xyz}"/>{geom}</collision></link>'
    )


def _joint(
    name: str, kind: str, parent: str, child: str, axis: str, lower: float, upper: float, effort: float, velocity: float
) -> str:
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="0 0 0"/><axis xyz="{axis}"/>'
        f'<limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/></joint>'
    )


def gripper_urdf(config: SimConfig) -> str:
    """URDF text of the gripper for ``config``'s stroke and finger geometry."""
    t, w, length = config.pad_thickness_m, config.pad_width_m, config.finger_length_m
    half_stroke = config.stroke_m / 2
    palm = (config.stroke_m + 2 * t + 0.004, PALM_DEPTH_M, PALM_HEIGHT_M)
    finger = (t, w, length)
    parts = [
        '<?xml version="1.0"?><robot name="two_finger_gripper">',
        _link("anchor", 0.0, None, (0, 0, 0)),
        _joint("x", "prismatic", "anchor", "x_link", "1 0 0", -1.0, 1.0, 500, 2.0),
        _link("x_link", 0.1, None, (0, 0, 0)),
        _joint("y", "prismatic", "x_link", "y_link", "0 1 0", -1.0, 1.0, 500, 2.0),
        _link("y_link", 0.1, None, (0, 0, 0)),
        _joint("z", "prismatic", "y_link", "z_link", "0 0 1", 0.0, 1.0, 500, 2.0),
        _link("z_link", 0.1, None, (0, 0, 0)),
        _joint("yaw", "revolute", "z_link", "palm", "0 0 1", -6.3, 6.3, 100, 10.0),
        _link("palm", 0.4, palm, (0, 0, length + PALM_HEIGHT_M / 2)),
        # the left finger moves along -x, the right along +x: a joint value q puts each inner face at +-q
        _joint("finger_left", "prismatic", "palm", "finger_left", "-1 0 0", 0.0, half_stroke, 200, 1.0),
        _link("finger_left", FINGER_MASS_KG, finger, (-t / 2, 0, length / 2), "0.15 0.15 0.15 1"),
        _joint("finger_right", "prismatic", "palm", "finger_right", "1 0 0", 0.0, half_stroke, 200, 1.0),
        _link("finger_right", FINGER_MASS_KG, finger, (t / 2, 0, length / 2), "0.15 0.15 0.15 1"),
        "</robot>",
    ]
    return "\n".join(parts)


def bin_urdf(
    config: SimConfig, *, clearance_m: float = BIN_CLEARANCE_M, wall_m: float = 0.01, height_m: float = 0.12
) -> str:
    """URDF text of the bin: four walls just outside the camera's view, so they never show in the heightmap."""
    inner = config.workspace_m / 2 + clearance_m
    walls = []
    for cx, cy, sx, sy in [
        (inner + wall_m / 2, 0.0, wall_m, 2 * inner + 2 * wall_m),
        (-inner - wall_m / 2, 0.0, wall_m, 2 * inner + 2 * wall_m),
        (0.0, inner + wall_m / 2, 2 * inner, wall_m),
        (0.0, -inner - wall_m / 2, 2 * inner, wall_m),
    ]:
        geom = f'<geometry><box size="{sx:.5f} {sy:.5f} {height_m:.5f}"/></geometry>'
        origin = f'<origin xyz="{cx:.5f} {cy:.5f} {height_m / 2:.5f}"/>'
        walls.append(f"<visual>{origin}{geom}</visual><collision>{origin}{geom}</collision>")
    return (
        '<?xml version="1.0"?><robot name="bin"><link name="walls">'
        '<inertial><mass value="0"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial>'
        + "".join(walls)
        + "</link></robot>"
    )


def write_cached(name: str, text: str) -> Path:
    """Write ``text`` to ``<cache>/<name>-<hash>.urdf`` unless it is already there; return the path."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = cache_dir() / f"{name}-{digest}.urdf"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{name}-", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    return path


def gripper_path(config: SimConfig) -> Path:
    return write_cached("gripper", gripper_urdf(config))


def bin_path(config: SimConfig) -> Path:
    return write_cached("bin", bin_urdf(config))
