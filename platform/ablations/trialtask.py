"""One trial attempt as the driver ships it to a worker (``TrialTask``), and the worker's directories for
it: the runs root it can write, its checkpoint dir (emptied once per forced run), its whole CPUs."""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ablations.upstream import UpstreamInfo


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs to run one trial attempt."""

    key: str
    stage: str
    step: str
    params: Mapping[str, Any]
    seed: int
    scale: str
    cpus: int
    run_id: str
    tracking_uri: str
    runs_root: str
    upstream: Mapping[str, UpstreamInfo] = field(default_factory=dict)
    logged_params: Mapping[str, Any] | None = None
    """The run's params (``ablations.runconfig``: step params with ``seed``, inherited grid values, the
    scale's settings), logged by the worker when the attempt starts (None: the driver logged them).
    Optional fields have class-level defaults, so a task pickled by an older driver still unpickles in a
    worker running newer code."""
    reserved_cpus: float = 1.0
    """The stage's ``resources.cpus`` (``cpus`` is it rounded down): what ``ctx.map``'s pool may use."""
    gpus: float = 0.0
    """The stage's ``resources.gpus``."""
    actors: int | str = 0
    """The stage's ``resources.actors``: the size of ``ctx.map``'s pool beyond the trial's own CPUs."""
    sync_checkpoints: bool = False
    """Mirror ``checkpoint_dir`` to the run (a multi-node cluster: a retry may land on another node)."""
    fresh_checkpoint: bool = False
    """``--force``: the first attempt of this run empties ``checkpoint_dir`` (what is in it was trained by
    an earlier run, perhaps with other code); a retry of the same run still resumes from it."""


def writable_root(root: Path) -> Path:
    """The driver's runs root if this node can write there (one machine, or a shared mount), else a
    node-local one: a laptop's path rarely exists on a cluster's workers."""
    try:
        (root / "checkpoints").mkdir(parents=True, exist_ok=True)
        return root
    except OSError:
        fallback = Path(tempfile.gettempdir()) / "ablations-runs"
        (fallback / "checkpoints").mkdir(parents=True, exist_ok=True)
        return fallback


def claim_checkpoint_dir(*, directory: Path, run_id: str) -> bool:
    """Empty ``directory`` for run ``run_id`` unless that run already claimed it; True if it was emptied.

    The owner is written beside the directory (``<key>.run``), not in it: a step, or a restore from the
    run's mirror, takes any file inside as a checkpoint. A retry of the same run (a lost worker) finds
    itself the owner and resumes; a forced run, a new run id, starts from nothing.
    """
    owner = directory.with_name(f"{directory.name}.run")
    with contextlib.suppress(OSError):
        if owner.read_text().strip() == run_id:
            return False
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = owner.with_name(f".{owner.name}.{uuid.uuid4().hex}")
    tmp.write_text(run_id)
    tmp.replace(owner)  # atomic: a retry never reads a half-written owner and clears the dir again
    return True


def cpus_for(reserved: float) -> int:
    """``ctx.cpus`` for a reservation: whole CPUs, at least one."""
    return max(1, math.floor(reserved))
