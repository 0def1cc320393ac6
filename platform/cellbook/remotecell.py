"""The service side of the hardware actor (``cellbook.cell``): starting it on the robot's node, stopping
it, and ``RemoteCell``, the cell protocol over it, for the job that runs in a booked slot.

``start_cell_actor`` makes the actor's capability and gives Ray only its digest; the ``RemoteCell`` it
returns is the one holder of the secret, adds it to every call that moves or changes the robot, and never
leaves the service's process (it refuses to be pickled). It declares none of the cell protocol's methods
(that is ``grasping.cell.Cell``'s): it forwards each motion and each answered call by name, and an
exception raised by the cell inside the actor is re-raised as itself (a ``CellFault`` stays a
``CellFault``); a lost actor, or one that does not answer in time, is ``CellUnavailable``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping
from typing import Any

import ray

from cellbook.cell import (
    ANSWERED,
    DEFAULT_NAME,
    GUARDED,
    MOTIONS,
    NAMESPACE,
    RESOURCE,
    CellError,
    CellHost,
    CellUnavailable,
    capability_digest,
    new_capability,
)

__all__ = ["RemoteCell", "start_cell_actor", "stop_cell_actor"]


def start_cell_actor(
    *,
    factory: str,
    kwargs: Mapping[str, Any] | None = None,
    name: str = DEFAULT_NAME,
    resource: str | None = RESOURCE,
    max_concurrency: int = 4,
    start_timeout_s: float = 300.0,
    release_grace_s: float = 2.0,
) -> RemoteCell:
    """Create the named hardware actor and start its cell; a bad cell config raises its own error here.

    Returns the one ``RemoteCell`` that holds the actor's capability (made here, never given to Ray):
    only calls through it move the robot. ``resource``: the custom resource that marks the robot's node
    (None only for a machine without one). Refused at once when no node has that resource or another
    actor holds it (one cell, one actor)."""
    try:
        ray.get_actor(name, namespace=NAMESPACE)
        raise RuntimeError(
            f"a hardware actor named {name!r} already runs in namespace {NAMESPACE!r}; "
            "one cell, one actor: stop the other service first"
        )
    except ValueError:
        pass  # no such actor: the normal case
    if resource:
        if ray.cluster_resources().get(resource, 0) < 1:
            raise RuntimeError(
                f"no Ray node has the {resource!r} resource: start the cell service on the robot's "
                f"computer, or join it to the cluster with --resources='{{\"{resource}\": 1}}'"
            )
        # an actor just killed frees its resource a moment later: allow that moment before refusing
        deadline = time.monotonic() + release_grace_s
        while ray.available_resources().get(resource, 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        if ray.available_resources().get(resource, 0) < 1:
            raise RuntimeError(
                f"the {resource!r} resource is held by another actor (another cell service?); "
                "one cell, one actor: stop the other one first"
            )
    options: dict[str, Any] = {
        "name": name,
        "namespace": NAMESPACE,
        "max_concurrency": max_concurrency,
        "max_restarts": 0,
        "max_task_retries": 0,
        "num_cpus": 0,
    }
    if resource:
        options["resources"] = {resource: 1}
    capability = new_capability()
    actor = (
        ray.remote(CellHost)
        .options(**options)
        .remote(factory=factory, kwargs=dict(kwargs or {}), verifier=capability_digest(capability))
    )
    try:
        ray.get(actor.start.remote(capability=capability), timeout=start_timeout_s)
    except ray.exceptions.GetTimeoutError:
        ray.kill(actor, no_restart=True)
        raise CellUnavailable(f"the hardware actor did not start its cell within {start_timeout_s} s") from None
    except BaseException as exc:
        ray.kill(actor, no_restart=True)
        raise _unwrap(exc) from None
    return RemoteCell(actor, capability=capability)


def stop_cell_actor(cell: RemoteCell, *, resource: str | None = RESOURCE, wait_s: float = 30.0) -> None:
    """Leave the cell (``__exit__``), end the actor, and return once its resource is free again (so the
    next service for this cell can start at once)."""
    try:
        ray.get(cell.actor.close.remote(capability=cell._capability), timeout=60)
    except Exception:  # noqa: BLE001 - the actor may already be gone; it is killed either way
        pass
    ray.kill(cell.actor, no_restart=True)
    if resource and ray.cluster_resources().get(resource, 0) >= 1:
        deadline = time.monotonic() + wait_s
        while ray.available_resources().get(resource, 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.1)


def _unwrap(exc: BaseException) -> BaseException:
    """The cell's own exception out of Ray's wrapper; a dead actor becomes ``CellUnavailable``."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause
        if isinstance(cause, BaseException):
            return cause
        return RuntimeError(str(exc))
    if isinstance(exc, ray.exceptions.UnserializableException):
        return CellError(str(exc))
    if isinstance(exc, (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError)):
        return CellUnavailable(f"the hardware actor is gone: {exc}")
    return exc


class RemoteCell:
    """The cell protocol over the hardware actor (``with cell``: entering does nothing, the actor owns the
    cell's lifetime). Made by ``start_cell_actor`` with the actor's capability, which it adds to every call
    that moves or changes the robot. It stays in the service's process: it refuses to be pickled (which
    would put the capability into a Ray task), and its repr names no secret."""

    def __init__(self, actor: Any, *, capability: bytes, timeout_s: float | None = None) -> None:
        self.actor = actor
        self._capability = capability
        self._timeout = timeout_s

    def __repr__(self) -> str:
        return f"RemoteCell(actor={self.actor!r})"

    def __reduce__(self) -> Any:
        raise TypeError("a RemoteCell holds the hardware actor's capability and stays in the cell service's process")

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        if method in GUARDED:
            kwargs["capability"] = self._capability
        try:
            return ray.get(getattr(self.actor, method).remote(*args, **kwargs), timeout=self._timeout)
        except ray.exceptions.GetTimeoutError:
            raise CellUnavailable(f"the hardware actor did not answer {method} within {self._timeout} s") from None
        except (
            ray.exceptions.RayTaskError,
            ray.exceptions.RayActorError,
            ray.exceptions.ActorUnavailableError,
            ray.exceptions.UnserializableException,
        ) as exc:
            raise _unwrap(exc) from None

    def __getattr__(self, name: str) -> Any:
        # The cell protocol is the science's (grasping.cell.Cell); here each of its calls is one call on the
        # actor, whatever it is named: a motion (MOTIONS, one at a time, guarded) or what the actor answers
        # at any time. Only names not set on the instance get here.
        if name in MOTIONS:
            return functools.partial(self._call, "motion", name)
        if name in ANSWERED:
            return functools.partial(self._call, name)
        if name == "workspace":  # fixed for the cell's lifetime: asked once, then an attribute
            self.workspace = self._call("workspace")
            return self.workspace
        raise AttributeError(
            f"{type(self).__name__} has no {name!r}: the cell's motions are {list(MOTIONS)}, "
            f"and it answers {sorted(ANSWERED)} and workspace"
        )

    # dunders are looked up on the class, never through __getattr__
    def __enter__(self) -> RemoteCell:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def clear_fault(self, *, only_recoverable: bool = True) -> dict[str, Any] | None:
        return self._call("clear_fault", only_recoverable=only_recoverable)
