"""One driver per sweep and runs dir at a time, and who the driver of a run was.

Two drivers of one sweep on one runs dir would run every trial twice, share ``checkpoints/<key>`` and mark
each other's live runs KILLED. So a driver holds an exclusive ``flock`` on
``<runs>/locks/<sweep>.lock`` for as long as it runs, with its pid and host written in the file; a second
driver is refused with them. The kernel drops the lock when its holder dies (``kill -9`` included), so a
dead driver's lock is simply taken over. Different sweeps have different locks and run side by side.

Each trial run is tagged with its driver (``DriverId``): the next driver marks a run left RUNNING as
KILLED only when that driver is proven dead (``proven_dead``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

from ablations.processes import alive, process_start

LOCKS_DIR = "locks"


@dataclass(frozen=True)
class DriverId:
    """A sweep driver: where it ran and which process it was (``start`` tells a recycled pid apart)."""

    host: str
    pid: int
    start: int
    runs_root: str

    def tag(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_tag(cls, text: str | None) -> DriverId | None:
        try:
            return cls(**json.loads(text or ""))
        except (ValueError, TypeError):
            return None


def this_driver(runs_root: Path) -> DriverId:
    return DriverId(
        host=socket.gethostname(), pid=os.getpid(), start=process_start(os.getpid()) or 0, runs_root=str(runs_root)
    )


def proven_dead(tag: str | None, *, me: DriverId) -> bool:
    """Whether the driver named by a run's driver tag is certainly gone, for ``me`` holding the sweep's lock.

    Proven: a driver on this runs dir (it held the lock ``me`` holds now), or one on this host whose process
    is gone. A run without the tag comes from a version that did not write it: as before, its driver is
    taken for dead (the lock is the only proof there is). A driver on another host with another runs dir
    cannot be checked from here, so its runs are left alone.
    """
    other = DriverId.from_tag(tag)
    if other is None or other.runs_root == me.runs_root:
        return True
    return other.host == me.host and not alive(other.pid, other.start)


class LockHeld(RuntimeError):
    """Another live driver holds the sweep's lock on this runs dir (the message names its pid and host)."""


def lock_path(runs_root: Path, sweep: str) -> Path:
    """The sweep's lock file: a readable slug of its name plus a hash, so that any name is a safe file name."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", sweep).strip("-.")[:60] or "sweep"
    return runs_root / LOCKS_DIR / f"{slug}-{hashlib.sha256(sweep.encode()).hexdigest()[:10]}.lock"


def _read(fd: int) -> dict:
    try:
        return json.loads(os.pread(fd, 65536, 0).decode() or "{}")
    except (OSError, ValueError):
        return {}


def _holder(fd: int) -> dict:
    """The holder's record; it writes it just after locking, so an empty file is read again a moment later."""
    deadline = time.monotonic() + 2.0
    while not (found := _read(fd)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return found


@contextlib.contextmanager
def sweep_lock(*, runs_root: Path, sweep: str, me: DriverId) -> Iterator[dict]:
    """Hold the sweep's lock for the block; yields the record of a dead driver whose lock was taken over
    (empty if the lock was free). ``LockHeld`` if a live driver holds it."""
    path = lock_path(runs_root, sweep)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited: Ray's and MLflow's processes never hold it
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held = _holder(fd)
            raise LockHeld(
                f"sweep {sweep!r} is already being run on {runs_root} by pid {held.get('pid', '?')} on host "
                f"{held.get('host', '?')} (since {held.get('since', '?')}: {held.get('command', '?')}); "
                f"wait for it to end or stop it; its lock is {path}"
            ) from None
        previous = _read(fd)
        record = {**asdict(me), "since": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        try:
            yield previous
        finally:
            os.ftruncate(fd, 0)  # a clean end leaves no holder to report
    finally:
        os.close(fd)


def describe(record: Mapping[str, object]) -> str:
    """A taken-over lock's holder, for the sweep's opening line."""
    return f"pid {record.get('pid', '?')} on {record.get('host', '?')}"
