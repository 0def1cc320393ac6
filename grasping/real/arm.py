"""UR5e motion through ur-rtde, with every target checked against the cell's limits before it is sent.

``UR5eArm`` wraps the two ur-rtde interfaces (``rtde_control.RTDEControlInterface`` sends motions,
``rtde_receive.RTDEReceiveInterface`` reads state). ``UR5eArm.connect(host, ...)`` builds them, importing
ur-rtde only then; the constructor takes ready interface objects, which is the one seam where a test
may stand in for the robot.

Safety order for every motion: validate the target against ``MotionLimits`` (box, z range, tilt) ->
read the controller's safety state -> send. Nothing reaches the controller for a target outside the
limits. Motions are sent asynchronously and polled, so that a protective stop, an e-stop or a lost
link during the motion becomes a ``CellFault`` at once and ``stop()`` from another thread can halt it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from grasping.real.drivers import import_driver
from grasping.real.faults import CellFault, FaultKind

# UR safety modes (RTDE "safety_mode"): which need a person and which clear after a pause.
_SAFETY_MODES = {
    1: ("normal", None),
    2: ("reduced", None),
    3: ("protective_stop", FaultKind.PROTECTIVE_STOP),
    4: ("recovery", FaultKind.SAFETY_FAULT),
    5: ("safeguard_stop", FaultKind.PROTECTIVE_STOP),
    6: ("system_emergency_stop", FaultKind.EMERGENCY_STOP),
    7: ("robot_emergency_stop", FaultKind.EMERGENCY_STOP),
    8: ("violation", FaultKind.SAFETY_FAULT),
    9: ("fault", FaultKind.SAFETY_FAULT),
    10: ("validate_joint_id", None),
    11: ("undefined", None),
    12: ("automatic_mode_safeguard_stop", FaultKind.PROTECTIVE_STOP),
    13: ("system_three_position_enabling_stop", FaultKind.PROTECTIVE_STOP),
}


class MotionRefused(ValueError):
    """A motion target violates the cell's limits; nothing was sent to the robot."""


def _check_interval(name: str, pair: tuple[float, float]) -> None:
    if not (
        isinstance(pair, tuple)
        and len(pair) == 2
        and all(isinstance(v, (int, float)) and math.isfinite(v) for v in pair)
        and pair[0] < pair[1]
    ):
        raise ValueError(f"MotionLimits.{name}={pair!r}: must be a (min, max) tuple of finite metres with min < max")


@dataclass(frozen=True)
class MotionLimits:
    """Where the TCP may be sent: an axis-aligned box in the base frame, a z range and a tilt bound."""

    x_m: tuple[float, float]
    """Allowed TCP x range in the base frame (covers the workspace box and the reset boxes)."""
    y_m: tuple[float, float]
    """Allowed TCP y range in the base frame."""
    z_m: tuple[float, float]
    """Allowed TCP z range: the lower bound keeps the fingertips off the box floor, the upper under the camera."""
    max_tilt_rad: float = math.pi / 2
    """Largest angle between the tool axis and straight down (pi/2: the tool never points upwards)."""
    max_speed_m_s: float = 1.0
    """Largest linear speed a motion may request."""
    max_accel_m_s2: float = 2.0
    """Largest linear acceleration a motion may request."""

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "z_m"):
            _check_interval(name, getattr(self, name))
        if not 0 < self.max_tilt_rad <= math.pi:
            raise ValueError(f"MotionLimits.max_tilt_rad={self.max_tilt_rad!r}: must be in (0, pi]")
        if not 0 < self.max_speed_m_s <= 3.0:
            raise ValueError(
                f"MotionLimits.max_speed_m_s={self.max_speed_m_s!r}: must be in (0, 3] (UR5e tool speed limit)"
            )
        if not 0 < self.max_accel_m_s2 <= 10.0:
            raise ValueError(f"MotionLimits.max_accel_m_s2={self.max_accel_m_s2!r}: must be in (0, 10]")

    def check(self, pose: Sequence[float], *, speed: float | None = None, accel: float | None = None) -> list[float]:
        """Return ``pose`` as 6 floats or raise ``MotionRefused`` naming the coordinate, value and range."""
        p = [float(v) for v in pose] if isinstance(pose, (list, tuple, np.ndarray)) else None
        if p is None or len(p) != 6 or not all(math.isfinite(v) for v in p):
            raise MotionRefused(f"target {pose!r}: must be 6 finite numbers (x, y, z, rx, ry, rz)")
        for axis, value, (lo, hi) in zip("xyz", p[:3], (self.x_m, self.y_m, self.z_m)):
            if not lo <= value <= hi:
                raise MotionRefused(
                    f"target {axis}={value:.4f} m is outside the cell's limits [{lo}, {hi}]; nothing was sent"
                )
        tilt = tool_tilt(p)
        if tilt > self.max_tilt_rad + 1e-9:
            raise MotionRefused(
                f"target tilt {math.degrees(tilt):.1f} deg from straight down exceeds "
                f"{math.degrees(self.max_tilt_rad):.1f} deg; nothing was sent"
            )
        if speed is not None and not 0 < speed <= self.max_speed_m_s:
            raise MotionRefused(f"speed={speed} m/s: must be in (0, {self.max_speed_m_s}]; nothing was sent")
        if accel is not None and not 0 < accel <= self.max_accel_m_s2:
            raise MotionRefused(f"acceleration={accel} m/s^2: must be in (0, {self.max_accel_m_s2}]; nothing was sent")
        return p

    def to_dict(self) -> dict[str, Any]:
        return {
            "x_m": list(self.x_m),
            "y_m": list(self.y_m),
            "z_m": list(self.z_m),
            "max_tilt_rad": self.max_tilt_rad,
            "max_speed_m_s": self.max_speed_m_s,
            "max_accel_m_s2": self.max_accel_m_s2,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MotionLimits:
        kw = dict(data)
        for k in ("x_m", "y_m", "z_m"):
            if k in kw and isinstance(kw[k], list):
                kw[k] = tuple(kw[k])
        return cls(**kw)


def top_down_pose(x: float, y: float, z: float, yaw: float) -> list[float]:
    """UR pose with the tool pointing straight down, turned by ``yaw`` about the base z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])  # Rz(yaw) Rx(pi)
    rv = cv2.Rodrigues(r)[0].ravel()
    return [float(x), float(y), float(z), *map(float, rv)]


def tool_tilt(pose: Sequence[float]) -> float:
    """Angle between the tool's z axis and straight down."""
    r = cv2.Rodrigues(np.asarray(pose[3:6], dtype=np.float64))[0]
    return float(math.acos(max(-1.0, min(1.0, -r[2, 2]))))


class UR5eArm:
    """Blocking, limit-checked, fault-aware motions of a UR5e."""

    def __init__(
        self,
        control: Any,
        receive: Any,
        *,
        limits: MotionLimits,
        speed_m_s: float = 0.25,
        accel_m_s2: float = 0.8,
        position_tolerance_m: float = 0.002,
        poll_s: float = 0.004,
        start_window_s: float = 1.0,
        timeout_margin_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 < speed_m_s <= limits.max_speed_m_s:
            raise ValueError(
                f"speed_m_s={speed_m_s!r}: must be in (0, {limits.max_speed_m_s}] (MotionLimits.max_speed_m_s)"
            )
        if not 0 < accel_m_s2 <= limits.max_accel_m_s2:
            raise ValueError(
                f"accel_m_s2={accel_m_s2!r}: must be in (0, {limits.max_accel_m_s2}] (MotionLimits.max_accel_m_s2)"
            )
        self.control, self.receive = control, receive
        self.limits = limits
        self.speed_m_s, self.accel_m_s2 = speed_m_s, accel_m_s2
        self.position_tolerance_m = position_tolerance_m
        self.poll_s, self.start_window_s, self.timeout_margin_s = poll_s, start_window_s, timeout_margin_s
        self._clock = clock
        self._stop = threading.Event()
        self._moving = threading.Lock()

    @classmethod
    def connect(
        cls,
        host: str,
        *,
        limits: MotionLimits,
        tcp_offset: Sequence[float] | None = None,
        payload_kg: float | None = None,
        **kwargs: Any,
    ) -> UR5eArm:
        """Open both ur-rtde interfaces to the controller at ``host`` (needs the ``real`` extra)."""
        rtde_control = import_driver("rtde_control", package="ur-rtde", purpose="UR5e motion")
        rtde_receive = import_driver("rtde_receive", package="ur-rtde", purpose="UR5e state")
        try:
            receive = rtde_receive.RTDEReceiveInterface(host)
            control = rtde_control.RTDEControlInterface(host)
        except RuntimeError as exc:
            raise CellFault(FaultKind.CONNECTION_LOST, f"cannot connect to the UR5e at {host}: {exc}") from None
        if tcp_offset is not None:
            control.setTcp(list(map(float, tcp_offset)))
        if payload_kg is not None:
            control.setPayload(float(payload_kg))
        return cls(control, receive, limits=limits, **kwargs)

    # --------------------------------------------------------------------------------- state

    def _call(self, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except RuntimeError as exc:  # ur-rtde raises RuntimeError when the link or the control script dies
            raise CellFault(FaultKind.CONNECTION_LOST, f"UR5e {what} failed: {exc}") from None

    def check_faults(self) -> None:
        """Raise ``CellFault`` if the controller is stopped, faulted or unreachable; cheap (RTDE reads)."""
        if not self._call("isConnected", self.receive.isConnected) or not self._call(
            "isConnected", self.control.isConnected
        ):
            raise CellFault(FaultKind.CONNECTION_LOST, "the RTDE link to the UR5e is down")
        if self._call("isEmergencyStopped", self.receive.isEmergencyStopped):
            raise CellFault(FaultKind.EMERGENCY_STOP, "the UR5e is emergency-stopped; release the e-stop and restart")
        if self._call("isProtectiveStopped", self.receive.isProtectiveStopped):
            raise CellFault(FaultKind.PROTECTIVE_STOP, "the UR5e is in a protective stop (collision or force limit)")
        mode = int(self._call("getSafetyMode", self.receive.getSafetyMode))
        name, kind = _SAFETY_MODES.get(mode, (f"mode {mode}", None))
        if kind is not None:
            raise CellFault(kind, f"the UR5e safety mode is {name}", detail={"safety_mode": mode})
        if not self._call("isProgramRunning", self.control.isProgramRunning):
            raise CellFault(FaultKind.CONNECTION_LOST, "the RTDE control script is not running on the controller")

    def tcp_pose(self) -> list[float]:
        return [float(v) for v in self._call("getActualTCPPose", self.receive.getActualTCPPose)]

    def status(self) -> dict[str, Any]:
        """Connected, safety mode and TCP pose; never raises."""
        try:
            return {
                "connected": bool(self.receive.isConnected()) and bool(self.control.isConnected()),
                "safety_mode": int(self.receive.getSafetyMode()),
                "protective_stop": bool(self.receive.isProtectiveStopped()),
                "emergency_stop": bool(self.receive.isEmergencyStopped()),
                "tcp_pose": [float(v) for v in self.receive.getActualTCPPose()],
                "moving": self._moving.locked(),
            }
        except RuntimeError as exc:
            return {"connected": False, "error": str(exc)}

    # --------------------------------------------------------------------------------- motion

    def move_to(self, pose: Sequence[float], *, speed: float | None = None, accel: float | None = None) -> list[float]:
        """Straight-line TCP motion (moveL); inside the convex limit box when both ends are.
        Returns the reached pose."""
        v = self.speed_m_s if speed is None else speed
        a = self.accel_m_s2 if accel is None else accel
        target = self.limits.check(pose, speed=v, accel=a)
        return self._run("moveL", target, lambda: self.control.moveL(target, v, a, True), v)

    def move_joints_to(
        self, pose: Sequence[float], *, speed_rad_s: float = 0.8, accel_rad_s2: float = 1.0
    ) -> list[float]:
        """Joint-space motion to a TCP pose (moveJ_IK), for long transfers; the target is checked the same way."""
        target = self.limits.check(pose)
        # 0.1 m/s is a floor on the TCP's mean speed in a joint move at these joint speeds: it sizes the timeout only
        return self._run(
            "moveJ_IK", target, lambda: self.control.moveJ_IK(target, speed_rad_s, accel_rad_s2, True), 0.1
        )

    def stop(self) -> None:
        """Halt now. Safe from any thread: a running motion sees the request within one poll and decelerates."""
        self._stop.set()
        if not self._moving.locked():
            try:
                self.control.stopL(2.0)
            except RuntimeError:
                pass  # nothing to stop on a dead link

    def disconnect(self) -> None:
        for iface in (self.control, self.receive):
            try:
                iface.disconnect()
            except RuntimeError:
                pass

    def _run(self, kind: str, target: list[float], send: Callable[[], Any], speed: float) -> list[float]:
        with self._moving:
            self._stop.clear()
            self.check_faults()
            before = self._call("getAsyncOperationProgressEx", self.control.getAsyncOperationProgressEx).operationId()
            if not self._call(kind, send):
                self.check_faults()
                raise CellFault(FaultKind.MOTION_FAILED, f"the controller rejected {kind} to {_fmt(target)}")
            start = self._call("getActualTCPPose", self.receive.getActualTCPPose)
            distance = math.dist(start[:3], target[:3])
            t0 = self._clock()
            deadline = t0 + distance / speed * 2.0 + self.timeout_margin_s
            seen = False
            stop_fn = self.control.stopJ if kind.startswith("moveJ") else self.control.stopL
            while True:
                status = self._call("getAsyncOperationProgressEx", self.control.getAsyncOperationProgressEx)
                # Until the controller shows this operation, the status register can still describe the
                # move before (finished), which is no arrival.
                seen = seen or status.operationId() != before or status.isAsyncOperationRunning()
                if seen and not status.isAsyncOperationRunning():
                    break
                if not seen and self._clock() - t0 > self.start_window_s:
                    break  # a very short move may finish unseen: the arrival check below decides
                if self._stop.is_set():
                    self._call("stop", lambda: stop_fn(2.0))
                    raise CellFault(FaultKind.STOPPED, f"{kind} to {_fmt(target)} stopped on request")
                try:
                    self.check_faults()
                except CellFault:
                    self._stop_quietly(stop_fn)
                    raise
                if self._clock() > deadline:
                    self._stop_quietly(stop_fn)
                    raise CellFault(
                        FaultKind.MOTION_FAILED, f"{kind} to {_fmt(target)} did not finish within {deadline - t0:.1f} s"
                    )
                time.sleep(self.poll_s)
            self.check_faults()
            reached = self.tcp_pose()
            miss = math.dist(reached[:3], target[:3])
            if miss > self.position_tolerance_m:
                raise CellFault(
                    FaultKind.MOTION_FAILED,
                    f"{kind} ended {miss * 1000:.1f} mm from its target {_fmt(target)}",
                    detail={"reached": reached, "target": target},
                )
            return reached

    def _stop_quietly(self, stop_fn: Callable[[float], Any]) -> None:
        try:
            stop_fn(2.0)
        except RuntimeError:
            pass


def _fmt(pose: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in pose) + ")"
