"""Robotiq 2F-85 client over the Robotiq URCap's ASCII socket on the UR controller (TCP port 63352).

The URCap exposes the gripper's registers as three-letter variables: ``SET VAR value [VAR value ...]``
answers ``ack``; ``GET VAR`` answers ``VAR value``. The ones used here: ``ACT`` (activate), ``ATR``
(auto-release, 0), ``GTO`` (go to the requested position), ``POS`` (requested position on SET, actual
on GET; 0 = open, 255 = closed), ``PRE`` (echo of the requested position), ``SPE``/``FOR`` (speed and
force, 0..255), ``STA`` (3 = activated), ``OBJ`` (0 moving, 1/2 stopped on an object while
opening/closing, 3 at the requested position) and ``FLT`` (fault code, 0 = none).

A move is: set POS, SPE, FOR and GTO in one command, wait until ``PRE`` echoes the request (the gripper
took it), then poll ``OBJ`` until the fingers stop. A grasp "holds" when the fingers stopped on an
object (``OBJ`` 1 or 2) rather than at the requested position.
"""

from __future__ import annotations

import enum
import re
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from grasping.real.faults import CellFault, FaultKind

URCAP_PORT = 63352
_REPLY = re.compile(rb"^(ack|[A-Z]{3} -?\d+)$")


class ObjectStatus(enum.IntEnum):
    """The ``OBJ`` register."""

    MOVING = 0
    DETECTED_OPENING = 1
    DETECTED_CLOSING = 2
    AT_POSITION = 3


@dataclass(frozen=True)
class GripResult:
    """Where the fingers stopped and why."""

    position: int
    """Actual finger position, 0 (open) .. 255 (closed)."""
    object_status: ObjectStatus
    opening_m: float
    """Distance between the finger pads implied by ``position``."""

    @property
    def holding(self) -> bool:
        """True when the fingers stopped on an object before reaching their target."""
        return self.object_status in (ObjectStatus.DETECTED_CLOSING, ObjectStatus.DETECTED_OPENING)


def _check_byte(name: str, value: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 255:
        raise ValueError(f"{name}={value!r}: must be an integer in [0, 255]")
    return value


class Robotiq2F85:
    """A 2F-85 reached through the URCap socket. ``with Robotiq2F85(host) as g: g.activate(); g.close_fingers()``."""

    def __init__(
        self,
        host: str,
        port: int = URCAP_PORT,
        *,
        timeout_s: float = 2.0,
        stroke_m: float = 0.085,
        open_position: int = 0,
        closed_position: int = 255,
        poll_s: float = 0.01,
    ) -> None:
        if not 0 <= open_position < closed_position <= 255:
            raise ValueError(
                f"open_position={open_position}, closed_position={closed_position}: need 0 <= open < closed <= 255"
            )
        self.host, self.port = host, port
        self.timeout_s = timeout_s
        self.stroke_m = stroke_m
        self.open_position, self.closed_position = open_position, closed_position
        self.poll_s = poll_s
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()  # one request/reply in flight: status() may come from another thread

    # ------------------------------------------------------------------ connection

    def connect(self) -> Robotiq2F85:
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
            except OSError as exc:
                raise CellFault(
                    FaultKind.CONNECTION_LOST, f"cannot reach the gripper URCap at {self.host}:{self.port}: {exc}"
                ) from None
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self

    def disconnect(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def __enter__(self) -> Robotiq2F85:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ------------------------------------------------------------------ protocol

    def _request(self, line: str) -> str:
        with self._lock:
            if self._sock is None:
                raise CellFault(FaultKind.CONNECTION_LOST, "gripper is not connected (call connect() first)")
            try:
                self._sock.sendall(line.encode("ascii") + b"\n")
                return self._read_reply(self._sock)
            except (TimeoutError, OSError) as exc:
                self.disconnect()
                raise CellFault(
                    FaultKind.CONNECTION_LOST, f"gripper link to {self.host}:{self.port} failed during {line!r}: {exc}"
                ) from None

    def _read_reply(self, sock: socket.socket) -> str:
        # The URCap answers without a trailing newline; a reply is complete at a newline or when it parses
        # and no more bytes follow within a moment (one request is in flight at a time).
        buf = b""
        deadline = time.monotonic() + self.timeout_s
        while True:
            chunk = sock.recv(1024)
            if not chunk:
                raise ConnectionError("the URCap closed the connection")
            buf += chunk
            if b"\n" in buf:
                return buf.split(b"\n", 1)[0].strip().decode("ascii", "replace")
            # a well-formed reply is done if nothing follows within 3 ms; anything else gets 50 ms to grow
            gap = 0.003 if _REPLY.match(buf.strip()) else 0.05
            ready, _, _ = select.select([sock], [], [], gap)
            if not ready:
                return buf.strip().decode("ascii", "replace")
            if time.monotonic() > deadline:
                raise TimeoutError(f"incomplete reply {buf!r}")

    def set(self, **values: int) -> None:
        """``SET`` one or more variables in one command; refuses anything but ``ack``."""
        cmd = "SET " + " ".join(f"{k.upper()} {int(v)}" for k, v in values.items())
        reply = self._request(cmd)
        if reply != "ack":
            raise CellFault(FaultKind.GRIPPER, f"gripper refused {cmd!r}: replied {reply!r}")

    def get(self, var: str) -> int:
        """``GET`` one variable's integer value."""
        var = var.upper()
        reply = self._request(f"GET {var}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != var or not re.fullmatch(r"-?\d+", parts[1]):
            raise CellFault(FaultKind.GRIPPER, f"gripper answered {reply!r} to 'GET {var}'")
        return int(parts[1])

    # ------------------------------------------------------------------ gripper

    def activate(self, *, timeout_s: float = 5.0) -> None:
        """Reset and activate (the fingers sweep once to find their range); no-op when already active."""
        if self.is_active():
            return
        self.set(ACT=0, ATR=0)
        self._wait(lambda: self.get("STA") == 0, timeout_s, "reset before activation")
        self.set(ACT=1)
        self._wait(lambda: self.get("STA") == 3, timeout_s, "activation (STA 3)")

    def is_active(self) -> bool:
        return self.get("STA") == 3

    def position(self) -> int:
        return self.get("POS")

    def object_status(self) -> ObjectStatus:
        return ObjectStatus(self.get("OBJ"))

    def fault_code(self) -> int:
        return self.get("FLT")

    def opening_m(self, position: int) -> float:
        """Pad distance for a finger position, linear between the calibrated open and closed positions."""
        p = min(max(position, self.open_position), self.closed_position)
        return self.stroke_m * (self.closed_position - p) / (self.closed_position - self.open_position)

    def move(self, position: int, *, speed: int = 255, force: int = 150, timeout_s: float = 5.0) -> GripResult:
        """Go to ``position`` (0 open .. 255 closed) and block until the fingers stop."""
        for name, v in (("position", position), ("speed", speed), ("force", force)):
            _check_byte(name, v)
        if not self.is_active():
            raise CellFault(FaultKind.GRIPPER, "gripper is not activated (call activate() first)")
        self.set(POS=position, SPE=speed, FOR=force, GTO=1)
        self._wait(lambda: self.get("PRE") == position, timeout_s, f"acknowledging position request {position}")
        status = [ObjectStatus.MOVING]

        def stopped() -> bool:
            status[0] = self.object_status()
            return status[0] != ObjectStatus.MOVING

        self._wait(stopped, timeout_s, f"the fingers to stop (target {position})")
        flt = self.fault_code()
        if flt != 0:
            raise CellFault(FaultKind.GRIPPER, f"gripper reports fault code {flt}", detail={"FLT": flt})
        pos = self.position()
        return GripResult(position=pos, object_status=status[0], opening_m=self.opening_m(pos))

    def open_fingers(self, *, speed: int = 255, force: int = 150) -> GripResult:
        """Open fully (the paper opens to the full 85 mm stroke before every grasp)."""
        return self.move(self.open_position, speed=speed, force=force)

    def close_fingers(self, *, speed: int = 255, force: int = 150) -> GripResult:
        """Close until the fingers meet or stop on an object; ``result.holding`` tells which."""
        return self.move(self.closed_position, speed=speed, force=force)

    def status(self) -> dict[str, object]:
        """Registers for a status report; never raises (a dead link reads as disconnected)."""
        if self._sock is None:
            return {"connected": False}
        try:
            return {
                "connected": True,
                "active": self.is_active(),
                "position": self.position(),
                "object": self.object_status().name,
                "fault": self.fault_code(),
            }
        except CellFault as exc:
            return {"connected": self._sock is not None, "error": str(exc)}

    def _wait(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise CellFault(FaultKind.GRIPPER, f"gripper timed out after {timeout_s:.1f} s waiting for {what}")
            time.sleep(self.poll_s)
