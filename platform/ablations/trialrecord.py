"""One trial as the platform knows it, from the driver to every reader of a sweep: ``TrialRecord``.

The sweep driver makes one per planned trial and fills it in as the trial runs (status, run, result,
timings); ``ablations.readback`` makes the same record from a sweep's runs, adding what the runs hold
(params, latest metrics, tags, lineage), for ``ablations runs``, the progress tables and the report. The
statuses are the platform's own; ``status_of`` is the one map from an MLflow run's status to them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

# Statuses of a trial as the platform sees them (MLflow's are FINISHED/FAILED/KILLED/RUNNING).
FINISHED, REUSED, FAILED, SKIPPED, RUNNING, PENDING = "finished", "reused", "failed", "skipped", "running", "pending"
_FROM_MLFLOW = {"FINISHED": FINISHED, "FAILED": FAILED, "RUNNING": RUNNING}


def status_of(mlflow_status: str | None) -> str:
    """A trial's status from its run's MLflow status: no run is pending, a KILLED run was skipped."""
    if mlflow_status is None:
        return PENDING
    return _FROM_MLFLOW.get(mlflow_status, SKIPPED)


@dataclass
class TrialRecord:
    """A trial: what the plan says it is, where it ran and what it returned; read back, what its run holds."""

    key: str
    stage: str
    name: str
    labels: Mapping[str, Any]
    """Grid values along its lineage and ``seed`` (what tells it apart in the sweep)."""
    status: str = PENDING
    run_id: str | None = None
    result: Mapping[str, Any] | None = None
    """The step's returned dict (``result.json``); None unless finished."""
    episodes: int = 0
    error: str | None = None
    skipped_because: str | None = None
    duration_s: float | None = None
    """Seconds from launch to end, as the driver saw them (a wait for CPUs included)."""
    step_s: float | None = None
    """Seconds the step itself took in its worker."""
    error_file: str | None = None
    """Where the error was kept when the server refused ``error.txt`` (None: it is the run's artifact)."""
    # What a read-back run holds (``ablations.readback``); empty in the driver.
    params: Mapping[str, Any] = field(default_factory=dict)
    """Its own params, JSON-decoded where they parse."""
    lineage_params: Mapping[str, Any] = field(default_factory=dict)
    """Its params, then those of every ancestor trial it does not set itself (nearest ancestor first)."""
    metrics: Mapping[str, float] = field(default_factory=dict)
    """Latest value of each metric (the last epoch, for per-epoch histories)."""
    tags: Mapping[str, str] = field(default_factory=dict)
    """Its run's tags."""
    upstream: Mapping[str, str] = field(default_factory=dict)
    """Needed stage -> trial key of the trial that fed this one."""
    upstream_runs: Mapping[str, str] = field(default_factory=dict)
    """Needed stage -> run id of the trial that fed this one."""

    @property
    def finished(self) -> bool:
        return self.status in (FINISHED, REUSED)

    @property
    def outputs(self) -> Mapping[str, Any]:
        """The result, empty unless finished (for readers that look values up)."""
        return self.result or {}

    @property
    def seed(self) -> Any:
        return self.labels.get("seed", self.params.get("seed"))

    def to_json(self) -> dict[str, Any]:
        """The entry of the sweep's trial list (``trials.json`` on its parent run)."""
        return {
            "key": self.key,
            "stage": self.stage,
            "name": self.name,
            "labels": dict(self.labels),
            "status": self.status,
            "run_id": self.run_id,
            "episodes": self.episodes,
        }
