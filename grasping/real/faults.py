"""``CellFault``: the one exception a cell raises when the hardware (or its stand-in) cannot go on.

A fault is not a bug in the caller: it is the cell telling the evaluation loop "stop here, a person or a
recovery routine must act". The real evaluation (``grasping.real_evaluation``) catches it, keeps every
pick it measured (a faulted pick is not counted) and ends its session ``interrupted``; the cell
service latches it, clearing a recoverable one (``fault.recoverable``) before the next job and the others
only when an operator says so. A fault drill (``grasping.real.drill.FaultDrill``, e.g. around the
pybullet cell) raises the same class, so a study's fault handling is exercised without a robot.
"""

from __future__ import annotations

import enum
from typing import Any


class FaultKind(enum.StrEnum):
    """What went wrong, coarse enough for a loop to act on."""

    PROTECTIVE_STOP = "protective_stop"
    """The controller stopped the arm (collision, force limit); clearable after a pause."""
    EMERGENCY_STOP = "emergency_stop"
    """An e-stop button is pressed; only a person can release it."""
    SAFETY_FAULT = "safety_fault"
    """The controller is in a safety violation or fault mode; only a person can clear it."""
    CONNECTION_LOST = "connection_lost"
    """A driver lost its link to the device (network, controller reboot, cable)."""
    MOTION_FAILED = "motion_failed"
    """A motion was rejected, timed out or ended away from its target."""
    GRIPPER = "gripper"
    """The gripper faulted, is not activated, or did not reach its command."""
    CAMERA = "camera"
    """The camera returned no frame or an unusable one."""
    STOPPED = "stopped"
    """``stop()`` interrupted a motion on request."""


# Kinds a loop may retry after ``home()`` without a person: a protective stop clears after its
# 5 s pause on a UR e-Series; a user's stop request is not a hardware problem at all.
_RECOVERABLE = frozenset({FaultKind.PROTECTIVE_STOP, FaultKind.MOTION_FAILED, FaultKind.STOPPED})


class CellFault(RuntimeError):
    """The cell cannot continue the current operation; ``kind`` says why, ``detail`` carries readings."""

    def __init__(self, kind: FaultKind, message: str, *, detail: dict[str, Any] | None = None) -> None:
        self.kind = FaultKind(kind)
        self.message = message
        self.detail = dict(detail or {})
        super().__init__(f"{self.kind.value}: {message}")

    def __reduce__(self) -> tuple[Any, ...]:
        # keyword-only ``detail`` and the two-part message need their own pickling: a fault raised in the
        # hardware actor's process reaches the job in another one as the same CellFault
        return (_restore, (self.kind.value, self.message, self.detail))

    @property
    def recoverable(self) -> bool:
        """True when the loop may home the arm and go on without a person."""
        return self.kind in _RECOVERABLE


def _restore(kind: str, message: str, detail: dict[str, Any]) -> CellFault:
    return CellFault(FaultKind(kind), message, detail=detail)
