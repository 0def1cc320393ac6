"""The hardware actor: one named Ray actor on the node with the ``robot_cell`` resource, hosting the cell.

The platform does not know the science: the cell is built inside the actor from an import path and
keyword arguments given in config (``grasping.sim.cell:SimCell``, ``grasping.real.cell:RealCell.from_file``).
Rules the actor enforces, because a robot is not a function to call again:

- One motion at a time. The actor is threaded (``max_concurrency``) so that ``status()`` and ``stop()``
  are answered while a motion runs; motions take a lock without waiting and a second one is refused
  (``CellBusy``) instead of queueing behind the first.
- A motion is never retried: the actor is created with ``max_restarts=0`` and ``max_task_retries=0``;
  a lost actor surfaces as ``CellUnavailable`` and the job that used it stops.
- A fault (any exception from a motion; the cell's own ``CellFault`` carries ``kind``/``recoverable``) is
  latched in ``status()``. A non-recoverable one (e-stop, safety fault, lost link) refuses further
  motions until an operator clears it; a recoverable one is cleared by the next job before it starts.
- The cell is built and entered in ``start()``, so a bad config (a corrupt calibration file) is refused
  when the actor starts, before any motion.
- It obeys only the service that started it. Any driver attached to the Ray cluster can look the actor up
  by name, so every call that moves or changes the robot (``start``, ``motion``, ``stop``, ``clear_fault``,
  ``close``) must carry a capability: 32 random bytes made by ``start_cell_actor`` and kept by the
  ``RemoteCell`` it returns (``cellbook.remotecell``). The actor gets only the capability's SHA-256 at
  construction (so not even the creation task Ray stores holds the secret), compares in constant time and
  refuses with ``CellForbidden``. No method returns it, and Ray's ``__ray_call__`` (run any closure on the
  actor) is refused, since a closure would reach the cell directly. ``status`` and ``workspace`` only
  read, and stay open.

This module holds the actor's body (``CellHost``, in the actor's process), the errors it raises, which cross the
process boundary as themselves (``describe_error`` words one for logs and the slot book), and the
capability check. The service side (``start_cell_actor``, ``stop_cell_actor`` and ``RemoteCell``, the
cell protocol over the actor) is ``cellbook.remotecell``'s.
"""

from __future__ import annotations

import hashlib
import hmac
import pickle
import pkgutil
import secrets
import threading
import time
import traceback
from collections.abc import Mapping
from typing import Any

NAMESPACE = "ablations"
DEFAULT_NAME = "robot-cell"
RESOURCE = "robot_cell"
MOTIONS = ("observe", "pick", "reset_scene", "home")
CAPABILITY_BYTES = 32
ANSWERED = frozenset({"stop", "status"})
"""The cell protocol's calls that the actor answers while a motion runs (its own methods of those names)."""
GUARDED = frozenset({"start", "motion", "stop", "clear_fault", "close"})
"""The actor's methods that move or change the robot: each needs the service's capability."""


class CellBusy(RuntimeError):
    """A motion was asked for while another one runs."""


class CellFaulted(RuntimeError):
    """The cell latched a fault that a person must clear before it moves again."""


class CellUnavailable(RuntimeError):
    """The hardware actor is gone (its process or node died) or never started."""


class CellError(RuntimeError):
    """An error of the cell whose own class could not cross process boundaries (not picklable)."""


class CellForbidden(PermissionError):
    """A call that moves or changes the robot came without the capability of the service that started the actor."""


def new_capability() -> bytes:
    """A fresh secret for one hardware actor (the service keeps it; the actor gets its digest)."""
    return secrets.token_bytes(CAPABILITY_BYTES)


def capability_digest(capability: bytes) -> bytes:
    """What the actor keeps to check a capability: its SHA-256 (the secret cannot be read back from it)."""
    return hashlib.sha256(capability).digest()


def _authorize(expected_digest: bytes, capability: object, call: str) -> None:
    """Refuse ``call`` unless ``capability`` hashes to ``expected_digest``; compared in constant time."""
    presented = capability if isinstance(capability, bytes) else b""
    if not hmac.compare_digest(hashlib.sha256(presented).digest(), expected_digest):
        given = "no capability" if capability is None else "a wrong capability"
        raise CellForbidden(
            f"{call} refused: this hardware actor obeys only the cell service that started it "
            f"({given} was given); book a slot through the cell service instead"
        )


def _no_closures(self: object, fn: object, *args: object, **kwargs: object) -> None:
    raise CellForbidden(
        "__ray_call__ refused: this hardware actor obeys only the cell service that started it; "
        "it runs no closures (one would reach the cell without the capability)"
    )


def _portable(exc: Exception) -> Exception:
    """``exc`` if it survives pickling (Ray ships it to the caller), else a ``CellError`` with its words."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any pickling failure means: send the words instead
        return CellError(f"{type(exc).__module__}.{type(exc).__name__}: {exc}")


def _fault_of(exc: BaseException, motion: str) -> dict[str, Any]:
    kind = getattr(exc, "kind", None)
    return {
        "motion": motion,
        "kind": getattr(kind, "value", kind) or type(exc).__name__,
        "message": str(exc),
        "recoverable": bool(getattr(exc, "recoverable", False)),
        "at": time.time(),
    }


class CellHost:
    """The actor's body (also usable in-process); wrapped with ``ray.remote`` by
    ``cellbook.remotecell.start_cell_actor``.

    ``verifier``: ``capability_digest(capability)`` of the capability every guarded call must carry."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # ray.remote wraps the class in a subclass that adds __ray_call__ (run any closure on the
        # instance, which would reach the cell without the capability): every subclass refuses it.
        cls.__ray_call__ = _no_closures  # type: ignore[attr-defined]

    def __init__(self, *, factory: str, kwargs: Mapping[str, Any] | None = None, verifier: bytes) -> None:
        if not isinstance(verifier, bytes) or len(verifier) != hashlib.sha256().digest_size:
            raise ValueError("verifier: give capability_digest(capability), 32 bytes")
        self._verifier = verifier  # never returned by any method: status() leaves it out
        self.factory, self.kwargs = factory, dict(kwargs or {})
        self._cell: Any = None
        self._motion_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._busy: tuple[str, float] | None = None
        self._fault: dict[str, Any] | None = None
        self._motions = 0
        self._started = time.time()

    def start(self, *, capability: bytes | None = None) -> dict[str, Any]:
        """Build and enter the cell (validating its config); returns the status."""
        _authorize(self._verifier, capability, "start()")
        if self._cell is None:
            if ":" not in self.factory:
                raise ValueError(f"cell factory {self.factory!r}: write 'package.module:Callable'")
            try:
                cell = pkgutil.resolve_name(self.factory)(**self.kwargs)
                cell.__enter__()
            except Exception as exc:
                portable = _portable(exc)
                if portable is exc:
                    raise
                raise portable from None
            self._cell = cell
        return self.status()

    # ------------------------------------------------------------------ answered at any time

    def status(self) -> dict[str, Any]:
        with self._state_lock:
            busy, fault, motions = self._busy, self._fault, self._motions
        cell_status: Any = None
        if self._cell is not None:
            try:
                cell_status = self._cell.status()
            except Exception as exc:  # noqa: BLE001 - a status call must answer even when the cell cannot
                cell_status = {"error": f"{type(exc).__name__}: {exc}"}
        return {
            "started": self._cell is not None,
            "factory": self.factory,
            "busy": None if busy is None else {"motion": busy[0], "for_s": round(time.time() - busy[1], 3)},
            "fault": fault,
            "motions": motions,
            "up_s": round(time.time() - self._started, 1),
            "cell": cell_status,
        }

    def workspace(self) -> Any:
        return _cell_of(self).workspace

    def stop(self, *, capability: bytes | None = None) -> None:
        """Stop any motion now (not under the motion lock: it must interrupt the one that holds it)."""
        _authorize(self._verifier, capability, "stop()")
        if self._cell is not None:
            self._cell.stop()

    def clear_fault(self, *, only_recoverable: bool = True, capability: bytes | None = None) -> dict[str, Any] | None:
        """Clear the latched fault (a recoverable one only, unless an operator asks for all); returns what was
        cleared."""
        _authorize(self._verifier, capability, f"clear_fault(only_recoverable={only_recoverable})")
        with self._state_lock:
            fault = self._fault
            if fault is None or (only_recoverable and not fault["recoverable"]):
                return None
            self._fault = None
            return fault

    # ------------------------------------------------------------------ motions, one at a time

    def motion(self, name: str, *args: Any, capability: bytes | None = None) -> Any:
        _authorize(self._verifier, capability, f"motion({name!r})")  # first: a stranger learns nothing more
        if name not in MOTIONS:
            raise ValueError(f"unknown motion {name!r}; allowed: {MOTIONS}")
        cell = _cell_of(self)
        if not self._motion_lock.acquire(blocking=False):
            busy = self._busy
            raise CellBusy(f"the cell is busy with {busy[0] if busy else 'a motion'}; one motion at a time")
        try:
            with self._state_lock:
                fault = self._fault
                if fault is not None and not fault["recoverable"]:
                    raise CellFaulted(
                        f"the cell latched a {fault['kind']} fault ({fault['message']}); "
                        "an operator must clear it first"
                    )
                self._busy = (name, time.time())
            try:
                out = getattr(cell, name)(*args)
            except Exception as exc:
                with self._state_lock:
                    self._fault = _fault_of(exc, name)
                portable = _portable(exc)
                if portable is exc:
                    raise
                raise portable from None
            with self._state_lock:
                self._motions += 1
            return out
        finally:
            with self._state_lock:
                self._busy = None
            self._motion_lock.release()

    def close(self, *, capability: bytes | None = None) -> None:
        _authorize(self._verifier, capability, "close()")
        if self._cell is not None:
            cell, self._cell = self._cell, None
            cell.__exit__(None, None, None)


def _cell_of(host: CellHost) -> Any:
    """The host's cell, once started (a function, not a method: Ray would expose a method to every caller)."""
    if host._cell is None:
        raise CellUnavailable("the cell is not started (call start())")
    return host._cell


def describe_error(exc: BaseException) -> str:
    """One line for logs and the slot book: the exception's class and message."""
    return f"{type(exc).__name__}: {exc}" if str(exc) else "".join(traceback.format_exception_only(exc)).strip()
