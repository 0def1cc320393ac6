"""Scene reset as data: a sequence of arm and gripper steps, loaded from JSON/YAML and checked before it runs.

The paper resets its real cell with two large boxes side by side (the left one holds the workspace) and
a small box with a movable bottom standing in the right one: picked blocks are dropped into the small
box; a reset carries it over the workspace, opens its bottom and lifts it away so the blocks fall
in a cluttered pile, then puts it back. The exact motions depend on the boxes, so the reset is a
configurable list of steps; ``two_box_reset(layout)`` builds that sequence from a handful of
measurements of the layout.

Every motion target of a sequence is checked against the arm's limits when the sequence is loaded
into a cell, so a bad step 7 is refused before step 1 lifts the box.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from grasping.real.arm import MotionLimits, MotionRefused, top_down_pose
from grasping.real.faults import CellFault, FaultKind

OPS = ("move", "gripper", "wait")
_STEP_FIELDS = {
    "move": {"op", "pose", "at", "joint", "speed", "note"},
    "gripper": {"op", "position", "speed", "force", "expect", "note"},
    "wait": {"op", "seconds", "note"},
}


class ResetArm(Protocol):
    def move_to(self, pose: Sequence[float], *, speed: float | None = None) -> Any: ...

    def move_joints_to(self, pose: Sequence[float]) -> Any: ...


class ResetGripper(Protocol):
    def move(self, position: int, *, speed: int = 255, force: int = 150) -> Any: ...


@dataclass(frozen=True)
class ResetStep:
    """One step: a move (``pose``), a gripper command (``position``) or a pause (``seconds``)."""

    op: str
    """``move``, ``gripper`` or ``wait``."""
    pose: tuple[float, ...] | None = None
    """move: UR TCP pose (x, y, z, rx, ry, rz) in the base frame."""
    joint: bool = False
    """move: joint-space motion (long transfers) instead of a straight line."""
    speed: float | int | None = None
    """move: linear speed m/s; gripper: 0..255. None: the default."""
    position: int | None = None
    """gripper: finger position 0 (open) .. 255 (closed)."""
    force: int | None = None
    """gripper: force 0..255."""
    expect: str | None = None
    """gripper: ``holding`` or ``empty``; a step whose gripper ends otherwise faults the reset."""
    seconds: float | None = None
    """wait: pause length."""
    note: str = ""
    """What the step is for, shown in errors and logs."""

    def to_dict(self) -> dict[str, Any]:
        keys = {
            "move": ("pose", "joint", "speed"),
            "gripper": ("position", "speed", "force", "expect"),
            "wait": ("seconds",),
        }[self.op]
        d: dict[str, Any] = {"op": self.op}
        for k in keys:
            v = getattr(self, k)
            if v is not None and not (k == "joint" and not v):
                d[k] = list(v) if k == "pose" else v
        if self.note:
            d["note"] = self.note
        return d


def _step_from_dict(i: int, raw: Any) -> ResetStep:
    where = f"reset step {i}"
    if not isinstance(raw, Mapping):
        raise ValueError(f"{where}: must be a mapping with an 'op', got {raw!r}")
    op = raw.get("op")
    if op not in OPS:
        raise ValueError(f"{where}: field 'op'={op!r}: must be one of {OPS}")
    where = f"reset step {i} ({op}{': ' + raw['note'] if raw.get('note') else ''})"
    for k in raw:
        if k not in _STEP_FIELDS[op]:
            raise ValueError(f"{where}: unknown field {k!r}; allowed for {op}: {sorted(_STEP_FIELDS[op])}")
    note = str(raw.get("note", ""))
    if op == "move":
        if ("pose" in raw) == ("at" in raw):
            raise ValueError(f"{where}: give exactly one of 'pose' (x, y, z, rx, ry, rz) or 'at' {{x, y, z, yaw}}")
        if "at" in raw:
            at = raw["at"]
            if not isinstance(at, Mapping) or set(at) - {"x", "y", "z", "yaw"} or not {"x", "y", "z"} <= set(at):
                raise ValueError(f"{where}: field 'at'={at!r}: must be a mapping with x, y, z and optional yaw")
            pose = top_down_pose(float(at["x"]), float(at["y"]), float(at["z"]), float(at.get("yaw", 0.0)))
        else:
            pose = raw["pose"]
            if not (isinstance(pose, (list, tuple)) and len(pose) == 6 and all(_num(v) for v in pose)):
                raise ValueError(f"{where}: field 'pose'={pose!r}: must be 6 finite numbers (x, y, z, rx, ry, rz)")
        speed = raw.get("speed")
        if speed is not None and not (_num(speed) and speed > 0):
            raise ValueError(f"{where}: field 'speed'={speed!r}: must be a positive number of m/s")
        return ResetStep(
            op="move", pose=tuple(float(v) for v in pose), joint=bool(raw.get("joint", False)), speed=speed, note=note
        )
    if op == "gripper":
        position = raw.get("position")
        position = {"open": 0, "close": 255}.get(position, position) if isinstance(position, str) else position
        for k, v in (("position", position), ("speed", raw.get("speed", 255)), ("force", raw.get("force", 150))):
            if not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255):
                raise ValueError(
                    f"{where}: field {k!r}={v!r}: must be an integer in [0, 255] (position also 'open'/'close')"
                )
        expect = raw.get("expect")
        if expect not in (None, "holding", "empty"):
            raise ValueError(f"{where}: field 'expect'={expect!r}: must be 'holding', 'empty' or absent")
        return ResetStep(
            op="gripper", position=position, speed=raw.get("speed"), force=raw.get("force"), expect=expect, note=note
        )
    seconds = raw.get("seconds")
    if not (_num(seconds) and 0 <= seconds <= 60):
        raise ValueError(f"{where}: field 'seconds'={seconds!r}: must be a number in [0, 60]")
    return ResetStep(op="wait", seconds=float(seconds), note=note)


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class ResetSequence:
    """The steps of a scene reset, in order."""

    steps: tuple[ResetStep, ...]
    """What the arm and gripper do."""
    name: str = "reset"
    """A label for logs."""

    def __post_init__(self) -> None:
        if not self.steps:
            raise ValueError("ResetSequence.steps: must hold at least one step")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<dict>") -> ResetSequence:
        if not isinstance(data, Mapping) or not isinstance(data.get("steps"), list):
            raise ValueError(f"{source}: a reset sequence must be a mapping with a list 'steps'")
        extra = set(data) - {"steps", "name"}
        if extra:
            raise ValueError(f"{source}: unknown field(s) {sorted(extra)}; allowed: name, steps")
        try:
            steps = tuple(_step_from_dict(i, s) for i, s in enumerate(data["steps"]))
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
        return cls(steps=steps, name=str(data.get("name", "reset")))

    @classmethod
    def from_file(cls, path: str | Path) -> ResetSequence:
        """JSON, or YAML for ``.yaml``/``.yml`` files."""
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            import yaml  # a core dependency; imported here because only file loading needs it

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
        return cls.from_dict(data, source=str(path))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "steps": [s.to_dict() for s in self.steps]}

    def check(self, limits: MotionLimits) -> None:
        """Refuse the whole sequence if any motion target or speed lies outside ``limits``."""
        for i, s in enumerate(self.steps):
            if s.op == "move":
                try:
                    limits.check(s.pose, speed=None if s.joint else s.speed)
                except MotionRefused as exc:
                    raise MotionRefused(
                        f"reset {self.name!r} step {i}{' (' + s.note + ')' if s.note else ''}: {exc}"
                    ) from None

    def run(self, arm: ResetArm, gripper: ResetGripper) -> None:
        """Execute the steps; a gripper expectation that fails raises ``CellFault`` (the box slipped)."""
        for i, s in enumerate(self.steps):
            if s.op == "move":
                if s.joint:
                    arm.move_joints_to(s.pose)
                else:
                    arm.move_to(s.pose, speed=s.speed)
            elif s.op == "gripper":
                kw = {k: v for k, v in (("speed", s.speed), ("force", s.force)) if v is not None}
                result = gripper.move(s.position, **kw)
                holding = bool(getattr(result, "holding", False))
                if (s.expect == "holding" and not holding) or (s.expect == "empty" and holding):
                    raise CellFault(
                        FaultKind.GRIPPER,
                        f"reset {self.name!r} step {i} ({s.note or 'gripper'}): expected "
                        f"the gripper to be {s.expect}, it is {'holding' if holding else 'empty'}",
                    )
            else:
                time.sleep(s.seconds)


@dataclass(frozen=True)
class TwoBoxLayout:
    """Measurements of the paper's reset hardware, in the base frame (metres, radians)."""

    handle: tuple[float, float, float] = (0.55, 0.32, 0.16)
    """Where the fingertips take the small box's handle while it stands in the right box."""
    handle_yaw: float = 0.0
    """Gripper yaw at the handle."""
    carry_z: float = 0.40
    """Height at which the box travels between the boxes (clears both walls)."""
    over_workspace: tuple[float, float, float] = (0.55, -0.02, 0.22)
    """Handle position with the small box resting low over the workspace, bottom still closed."""
    bottom_release: tuple[float, float, float] = (0.0, -0.05, 0.0)
    """Handle offset that slides the movable bottom open against the left box's stop."""
    lift_z: float = 0.36
    """Height the box is raised to (slowly) so the blocks spill out as a cluttered pile."""
    spill_speed_m_s: float = 0.05
    """Speed of that lift: slow enough for the blocks to roll apart, not fly."""
    speed_m_s: float = 0.25
    """Speed of the other moves."""
    settle_s: float = 1.0
    """Pause after the spill for the pile to come to rest."""


def two_box_reset(layout: TwoBoxLayout = TwoBoxLayout()) -> ResetSequence:
    """The paper's reset: carry the small box over the workspace, open its bottom, lift it, put it back."""
    hx, hy, hz = layout.handle
    ox, oy, oz = layout.over_workspace
    dx, dy, dz = layout.bottom_release
    yaw, v = layout.handle_yaw, layout.speed_m_s

    def at(x: float, y: float, z: float) -> tuple[float, ...]:
        return tuple(top_down_pose(x, y, z, yaw))

    steps = [
        ResetStep(op="gripper", position=0, note="open"),
        ResetStep(op="move", pose=at(hx, hy, layout.carry_z), joint=True, note="above the small box"),
        ResetStep(op="move", pose=at(hx, hy, hz), speed=v, note="down to the handle"),
        ResetStep(op="gripper", position=255, force=255, expect="holding", note="take the handle"),
        ResetStep(op="move", pose=at(hx, hy, layout.carry_z), speed=v, note="lift out of the right box"),
        ResetStep(op="move", pose=at(ox, oy, layout.carry_z), speed=v, note="carry over the workspace"),
        ResetStep(op="move", pose=at(ox, oy, oz), speed=v, note="lower into the left box"),
        ResetStep(op="move", pose=at(ox + dx, oy + dy, oz + dz), speed=0.05, note="slide the bottom open"),
        ResetStep(
            op="move", pose=at(ox + dx, oy + dy, layout.lift_z), speed=layout.spill_speed_m_s, note="lift: blocks spill"
        ),
        ResetStep(op="wait", seconds=layout.settle_s, note="let the pile settle"),
        ResetStep(op="move", pose=at(hx, hy, layout.carry_z), speed=v, note="back over the right box"),
        ResetStep(op="move", pose=at(hx, hy, hz), speed=v, note="set the box down (its bottom closes on the floor)"),
        ResetStep(op="gripper", position=0, expect="empty", note="release the handle"),
        ResetStep(op="move", pose=at(hx, hy, layout.carry_z), speed=v, note="clear the box"),
    ]
    return ResetSequence(steps=tuple(steps), name="two_box")
