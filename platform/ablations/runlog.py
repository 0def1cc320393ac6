"""A trial run's live log: metrics and tags sent to MLflow while the step runs, frequent points in batches.

A step's ``ctx.log_metrics`` is sent at once, as it always was: an epoch's metrics are on the server
before the step goes on, so a worker killed right after them (the retry resumes from the checkpoint)
loses none. ``batched=True`` points (a loss every few optimizer steps) and the progress tag wait in a
queue instead, sent by a background thread at most every ``interval_s`` and taken along by every
immediate call: a busy worker on a 2-core machine makes one request every few seconds, not one per
point. A send that fails in the background is raised by the next call, so a step still learns that
its tracking broke. A hard kill may lose the last ``interval_s`` of queued points, never an immediate one.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping

from mlflow import MlflowClient
from mlflow.entities import Metric, RunTag

FLUSH_S = float(os.environ.get("ABLATIONS_METRICS_FLUSH_S", "3"))
"""Seconds at most between two background sends of queued points (``$ABLATIONS_METRICS_FLUSH_S``)."""
_METRICS_PER_REQUEST, _TAGS_PER_REQUEST = 1000, 100  # MLflow's limits on one log_batch


class RunLog:
    """Queued and immediate metrics and tags of one run (thread-safe)."""

    def __init__(self, client: MlflowClient, run_id: str, *, interval_s: float = FLUSH_S) -> None:
        self._client, self._run_id, self._interval = client, run_id, max(0.05, interval_s)
        self._metrics: list[Metric] = []
        self._tags: dict[str, str] = {}
        self._lock = threading.Lock()  # guards the queue and the error
        self._sending = threading.Lock()  # one send at a time: points reach the server in the order logged
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def log(self, metrics: Mapping[str, float], *, step: int | None = None, batched: bool = False) -> None:
        """Metrics at ``step`` (0 when None), timestamped now; sent now unless ``batched``."""
        now = int(time.time() * 1000)
        with self._lock:
            self._metrics += [Metric(k, float(v), now, step or 0) for k, v in metrics.items()]
        self._after_queueing(batched=batched)

    def set_tag(self, key: str, value: str, *, batched: bool = True) -> None:
        """A tag; queued ones keep only their latest value (a progress count overwrites the last one)."""
        with self._lock:
            self._tags[key] = value
        self._after_queueing(batched=batched)

    def flush(self) -> None:
        """Send everything queued now; raises what a background send failed with since the last call."""
        self._send()
        with self._lock:
            error, self._error = self._error, None
        if error is not None:
            raise error

    def close(self) -> None:
        """Stop the background thread and send what is left (raising as ``flush``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.flush()

    def _after_queueing(self, *, batched: bool) -> None:
        if not batched:
            self.flush()
            return
        with self._lock:
            error = self._error
            if self._thread is None and not self._stop.is_set():
                # Started on the first queued point: a step that never batches runs no thread.
                self._thread = threading.Thread(target=self._loop, name=f"runlog-{self._run_id[:8]}", daemon=True)
                self._thread.start()
        if error is not None:
            self.flush()  # raises it, once

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            self._send()

    def _send(self) -> None:
        with self._sending:
            with self._lock:
                metrics, self._metrics = self._metrics, []
                tags, self._tags = self._tags, {}
            if not metrics and not tags:
                return
            tag_items = [RunTag(k, v) for k, v in tags.items()]
            try:
                for i in range(0, max(len(metrics), 1), _METRICS_PER_REQUEST):
                    first = i == 0  # the tags ride along with the first request
                    self._client.log_batch(
                        self._run_id,
                        metrics=metrics[i : i + _METRICS_PER_REQUEST],
                        tags=tag_items[:_TAGS_PER_REQUEST] if first else [],
                    )
                for j in range(_TAGS_PER_REQUEST, len(tag_items), _TAGS_PER_REQUEST):
                    self._client.log_batch(self._run_id, tags=tag_items[j : j + _TAGS_PER_REQUEST])
            except Exception as e:  # noqa: BLE001 - kept for the step's next call; MLflow already retried
                with self._lock:
                    self._error = self._error or e
