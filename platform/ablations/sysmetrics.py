"""MLflow system metrics of a trial's run: CPU, memory, disk, network (and GPU where MLflow can read it).

A training step asks for them (``ctx.log_system_metrics()``); MLflow's own monitor samples this machine
every ``sampling_interval_s`` into ``system/*`` metrics of the run, as ``log_system_metrics=True`` does for
a fluent run. Its loop logs only after a full interval, so a trial shorter than one (smoke scale) would
have none: ``stop`` logs what was sampled since the last point. A machine where the monitor cannot start
(psutil missing) trains on without them, saying so once.
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Any

SAMPLING_S = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "10"))
"""Seconds between samples (MLflow's own variable, and its default)."""


class SystemMetrics:
    """One run's system-metrics monitor, started at construction; ``stop()`` ends it."""

    def __init__(self, *, run_id: str, tracking_uri: str, sampling_interval_s: float = SAMPLING_S) -> None:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        # MLflow says at INFO that it started, stopped and found no GPU: noise in a sweep's console.
        logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)
        # resume_logging: a retry of the trial in the same run continues its steps instead of restarting at 0.
        self._monitor: Any = SystemMetricsMonitor(
            run_id, sampling_interval=sampling_interval_s, resume_logging=True, tracking_uri=tracking_uri
        )
        self._monitor.start()

    def stop(self) -> None:
        """End the monitor, logging the samples its loop had not logged yet."""
        monitor = self._monitor
        monitor._shutdown_event.set()
        if monitor._process is not None:
            monitor._process.join(timeout=30)
            monitor._process = None
        try:
            pending = monitor.aggregate_metrics()
            if pending:
                monitor.publish_metrics(pending)
            monitor.mlflow_logger.flush()
        except Exception as e:  # noqa: BLE001 - the step's own outcome matters more than its last sample
            warnings.warn(f"system metrics: the last samples were not logged: {e}", stacklevel=2)


def start_system_metrics(*, run_id: str, tracking_uri: str) -> SystemMetrics | None:
    """The run's monitor, or None (with a warning saying why) where it cannot start."""
    try:
        return SystemMetrics(run_id=run_id, tracking_uri=tracking_uri)
    except Exception as e:  # noqa: BLE001 - e.g. psutil missing: training goes on without them
        warnings.warn(
            f"system metrics are off for run {run_id}: {e} (they need psutil: pip install psutil)", stacklevel=2
        )
        return None
