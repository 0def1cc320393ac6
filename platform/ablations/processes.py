"""Processes named by pid and start time: whether the one recorded still runs (a recycled pid is not
taken for it), who its parent is, and stopping a process group that is not our child. The tracking
server's records (``ablations.server``) and the sweep lock (``ablations.sweeplock``) use them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_start(pid: int) -> int | None:
    """When ``pid`` started (clock ticks since boot, from ``/proc``), so that a recycled pid is not taken
    for the process it once named; None if no such process or a zombie; 0 where ``/proc`` is missing."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        if Path("/proc/self/stat").exists():
            return None
        return 0 if _pid_alive(pid) else None
    fields = stat[stat.rindex(")") + 2 :].split()  # the name in parentheses may hold spaces
    return None if fields[0] in ("Z", "X") else int(fields[19])


def alive(pid: int, start: int = 0) -> bool:
    """True if ``pid`` runs and (when ``start`` is known) is the process that started at ``start``."""
    now = process_start(pid)
    return now is not None and (not start or not now or now == start)


def parent_of(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2 :].split()[1])


def owner_of(pid: int) -> tuple[int, int]:
    """(pid, start) of the live parent of a server found running, or (0, 0) if it was orphaned."""
    ppid = parent_of(pid) or 0
    if ppid <= 1 or ppid == pid:  # re-parented to init: whoever started it is gone
        return 0, 0
    return ppid, process_start(ppid) or 0


def stop_group(pid: int, start: int, *, timeout_s: float = 15.0) -> None:
    """Stop a server's process group that is not this process's child (its starter has gone)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not alive(pid, start):
            break
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, sig)
        deadline = time.monotonic() + timeout_s
        while alive(pid, start) and time.monotonic() < deadline:
            time.sleep(0.1)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)  # the uvicorn child may outlive its parent a moment
