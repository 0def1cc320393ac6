"""How far a running trial is: what its step reports (``ctx.report_progress``), and how the sweep shows it.

The worker keeps the count in one tag of the trial's run (``ablations.trial_progress``, JSON), rewritten
as it advances and sent with the run's queued points (``ablations.runlog``): any reader of the run sees
it, on any node, with no channel of its own. The driver reads the tags of every running trial of its
sweep in one search every few seconds, on a thread of its own (``ProgressPoller``: a slow or flaky server,
whose requests MLflow retries for minutes, never holds up the launch/wait loop), and the display shows
``epoch 3/8 · ETA 2m10s`` beside the trial.

The ETA extrapolates the rate since the count started in this attempt (a resumed training starts past
zero, so its rate counts only the epochs it ran), from the time of the last report.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import asdict, dataclass
from typing import Any

from mlflow import MlflowClient

from ablations.track import MLFLOW_PARENT

PROGRESS_TAG = "ablations.trial_progress"


@dataclass(frozen=True)
class TrialProgress:
    """``done`` of ``total`` ``unit`` (``epoch``, ``picks``) at ``at_ms``, counted from ``since_done`` at
    ``since_ms`` in this attempt."""

    unit: str
    done: float
    total: float
    at_ms: int
    since_ms: int
    since_done: float

    @classmethod
    def report(
        cls, previous: TrialProgress | None, *, done: float, total: float, unit: str, now_ms: int
    ) -> TrialProgress:
        """The next count: a new unit or total (the step moved on to another phase) restarts the clock."""
        if previous is None or previous.unit != unit or previous.total != total or done < previous.done:
            return cls(
                unit=unit, done=float(done), total=float(total), at_ms=now_ms, since_ms=now_ms, since_done=float(done)
            )
        return cls(
            unit=unit,
            done=float(done),
            total=float(total),
            at_ms=now_ms,
            since_ms=previous.since_ms,
            since_done=previous.since_done,
        )

    def to_tag(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_tag(cls, text: str | None) -> TrialProgress | None:
        """The tag's progress, or None for a missing or unreadable tag (a display never fails on it)."""
        try:
            raw: dict[str, Any] = json.loads(text or "")
            return cls(
                unit=str(raw["unit"]),
                done=float(raw["done"]),
                total=float(raw["total"]),
                at_ms=int(raw["at_ms"]),
                since_ms=int(raw["since_ms"]),
                since_done=float(raw["since_done"]),
            )
        except (ValueError, TypeError, KeyError):
            return None

    def eta_s(self, now_ms: int) -> float | None:
        """Seconds left at the rate so far (None until the count has moved)."""
        ran, elapsed_s = self.done - self.since_done, (self.at_ms - self.since_ms) / 1000
        if ran <= 0 or elapsed_s <= 0 or self.total <= 0:
            return None
        left = max(0.0, self.total - self.done) / (ran / elapsed_s)
        return max(0.0, left - max(0, now_ms - self.at_ms) / 1000)

    def describe(self, now_ms: int) -> str:
        """``epoch 3/8 · ETA 2m10s`` (no ETA until the count has moved)."""
        text = f"{self.unit} {_count(self.done)}/{_count(self.total)}"
        eta = self.eta_s(now_ms)
        return text if eta is None else f"{text} · ETA {format_duration(eta)}"


def _count(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


def format_duration(seconds: float) -> str:
    """``45s``, ``2m10s``, ``1h05m``: as precise as an estimate deserves."""
    s = max(0, math.ceil(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def running_progress(client: MlflowClient, *, experiment_id: str, parent_id: str) -> dict[str, TrialProgress]:
    """Run id -> progress of every RUNNING child of ``parent_id`` that reported some: one search."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"tags.`{MLFLOW_PARENT}` = '{parent_id}' and attributes.status = 'RUNNING'",
        max_results=1000,
    )
    found = {r.info.run_id: TrialProgress.from_tag(r.data.tags.get(PROGRESS_TAG)) for r in runs}
    return {run_id: p for run_id, p in found.items() if p is not None}


class ProgressPoller:
    """``running_progress`` every ``interval_s`` on a daemon thread; ``latest()`` is the last answer."""

    def __init__(self, client: MlflowClient, *, experiment_id: str, parent_id: str, interval_s: float = 5.0) -> None:
        self._client, self._exp, self._parent, self._interval = client, experiment_id, parent_id, interval_s
        self._latest: dict[str, TrialProgress] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="trial-progress", daemon=True)
        self._thread.start()

    def latest(self) -> dict[str, TrialProgress]:
        return self._latest

    def stop(self) -> None:
        self._stop.set()  # not joined: a request in flight ends on its own, the thread is a daemon

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self._latest = running_progress(self._client, experiment_id=self._exp, parent_id=self._parent)
            except Exception:  # noqa: BLE001 - the display only: the next poll tries again
                continue
