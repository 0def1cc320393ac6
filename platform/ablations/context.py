"""What a step sees as ``ctx`` inside a Ray worker (``TrialContext``), and the worker-side entry point of
a trial (``run_trial``: params, the step, its JSON-checked result and ``result.json``), which the cell
service's booked jobs run too, with a ctx of their own.

The task it runs is ``ablations.trialtask``'s, the upstream trials it reads ``ablations.upstream``'s.

``TrialContext`` satisfies the step-context protocol structurally (the platform does not import the
science): ``scale``, ``seed``, ``cpus``, ``workdir``, ``checkpoint_dir``, ``upstream(stage)``,
``gathered(stage)``, ``registered_model``, ``log_params``, ``log_metrics``, ``report_progress``,
``log_system_metrics``, ``log_artifact``, ``log_episode``, ``log_model``, ``map``, ``serve`` and
``map_batches``. It logs into the trial's child run through the tracking server whose URI the driver passed
in, so workers on any node write to the same place and never touch the database behind it. What it reads
(upstream trials, registered models, and the dataset lineage of what it reads and logs) is
``ablations.trialinputs``'s; a model it logs, ``ablations.modellog``'s; metrics and progress go out through
``ablations.runlog`` and ``ablations.trialprogress``; ``map`` runs on an actor pool (``ablations.pool``) or
through any ``Mapper`` (``ablations.mapper``), ``serve`` is ``ablations.serve``'s, ``map_batches``
``ablations.batches``'.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from mlflow import MlflowClient

from ablations.checkpoints import CheckpointSync
from ablations.mapper import InProcessMapper, Mapper
from ablations.modellog import log_torch_model
from ablations.pool import PoolMapper, PoolStats
from ablations.runlog import RunLog
from ablations.stepsig import import_step
from ablations.track import (
    EPISODES_DIR,
    STEP_SECONDS,
    TAG_EPISODES,
    TAG_STEP_STARTED,
    ArtifactRejected,
    guard_uploads,
    log_metrics,
    log_params,
    log_result,
    quiet_mlflow,
)
from ablations.trialinputs import TrialInputs
from ablations.trialprogress import PROGRESS_TAG, TrialProgress
from ablations.trialtask import TrialTask, claim_checkpoint_dir, writable_root
from ablations.upstream import UpstreamRun

__all__ = ["TrialContext", "run_trial"]

T = TypeVar("T")
R = TypeVar("R")


class TrialContext:
    """The ``ctx`` of one trial attempt."""

    def __init__(self, task: TrialTask, *, mapper: Mapper | None = None, pooled: bool = False) -> None:
        """``pooled``: ``map`` runs on an actor pool (in a Ray worker); else ``mapper``, else in process."""
        quiet_mlflow()
        # A read-only or full store fails the step's uploads at once, with the reason, not in minutes.
        guard_uploads(tracking_uri=task.tracking_uri, runs_root=Path(task.runs_root))
        self._task = task
        self._client = MlflowClient(tracking_uri=task.tracking_uri)
        self._root = root = writable_root(Path(task.runs_root))
        # Kept across retries on this node; mirrored to the run when the task asks (ablations.checkpoints).
        self._checkpoint_dir = root / "checkpoints" / task.key
        if task.fresh_checkpoint:
            claim_checkpoint_dir(directory=self._checkpoint_dir, run_id=task.run_id)
        self._checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self._workdir = Path(tempfile.mkdtemp(prefix=f"ablations-{task.key}-"))
        self._inputs = TrialInputs(
            client=self._client,
            run_id=task.run_id,
            stage=task.stage,
            upstream=task.upstream,
            tracking_uri=task.tracking_uri,
            cache_root=root / "cache",
        )
        if pooled:
            mapper = PoolMapper(cpus=task.reserved_cpus, gpus=task.gpus, actors=task.actors, on_stats=self.record_pool)
        self._mapper = mapper or InProcessMapper()
        self.episodes = 0
        self._maps = 0
        self.pool_stats: list[PoolStats] = []
        """Stats of every pool ``ctx.map`` ran in this attempt (also logged as ``pool_*`` metrics)."""
        # Metrics and the progress tag as they happen, frequent ones in batches (ablations.runlog).
        self._runlog = RunLog(self._client, task.run_id)
        self._progress: TrialProgress | None = None
        self._system: Any = None

    @property
    def scale(self) -> str:
        return self._task.scale

    @property
    def seed(self) -> int:
        return self._task.seed

    @property
    def cpus(self) -> int:
        return self._task.cpus

    @property
    def workdir(self) -> Path:
        return self._workdir

    @property
    def checkpoint_dir(self) -> Path:
        return self._checkpoint_dir

    @property
    def run_id(self) -> str:
        """The MLflow run this trial logs into (not part of the step protocol)."""
        return self._task.run_id

    def upstream(self, stage: str) -> UpstreamRun:
        return self._inputs.upstream(stage)

    def gathered(self, stage: str) -> list[UpstreamRun]:
        """Every trial of a stage this one gathers (its ``gather``), in plan order."""
        return self._inputs.gathered(stage)

    def registered_model(self, uri: str, *, field: str = "models") -> UpstreamRun:
        """The finished run behind ``models:/NAME@ALIAS``, read as an upstream trial (``ablations.trialinputs``)."""
        return self._inputs.registered_model(uri, field=field)

    def log_params(self, params: Mapping[str, Any]) -> None:
        log_params(self._client, self.run_id, params)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None, *, batched: bool = False) -> None:
        """Sent now; ``batched``: queued and sent within a few seconds with other queued points (a loss
        every few steps), which a hard kill of the worker may lose."""
        self._runlog.log(metrics, step=step, batched=batched)

    def report_progress(self, *, done: float, total: float, unit: str) -> None:
        """How far the step is (``done`` of ``total`` ``unit``): the sweep shows it with an ETA."""
        self._progress = TrialProgress.report(
            self._progress, done=done, total=total, unit=unit, now_ms=int(time.time() * 1000)
        )
        self._runlog.set_tag(PROGRESS_TAG, self._progress.to_tag())

    def log_system_metrics(self) -> None:
        """MLflow's system metrics (``system/*``: CPU, memory, disk, network, GPU) for the rest of the attempt."""
        if self._system is None:
            from ablations.sysmetrics import start_system_metrics

            self._system = start_system_metrics(run_id=self.run_id, tracking_uri=self._task.tracking_uri) or False

    def flush_logs(self) -> None:
        """Send the queued points now (raising what a background send failed with)."""
        self._runlog.flush()

    def log_artifact(self, local_path: Path, artifact_path: str | None = None) -> None:
        local_path = Path(local_path)
        if local_path.is_dir():
            self._client.log_artifacts(self.run_id, str(local_path), artifact_path)
            logged_at = artifact_path or ""
        elif local_path.is_file():
            self._client.log_artifact(self.run_id, str(local_path), artifact_path)
            logged_at = f"{artifact_path.strip('/')}/{local_path.name}" if artifact_path else local_path.name
        else:
            raise FileNotFoundError(f"log_artifact: {local_path} does not exist")
        if logged_at:  # a Parquet dataset is also a dataset input of the run that made it (ablations.datasets)
            self._inputs.log_produced(local_path, artifact_path=logged_at)

    def log_episode(self, rrd_path: Path) -> None:
        rrd_path = Path(rrd_path)
        if not rrd_path.is_file():
            raise FileNotFoundError(f"log_episode: {rrd_path} is not a file")
        self._client.log_artifact(self.run_id, str(rrd_path), EPISODES_DIR)
        self.episodes += 1
        self._client.set_tag(self.run_id, TAG_EPISODES, str(self.episodes))

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_workers: int | None = None,
        on_done: Callable[[T, R], None] | None = None,
    ) -> list[R]:
        if on_done is None:  # a Mapper from before on_done keeps working
            return self._mapper.map(fn, items, num_workers=num_workers)
        return self._mapper.map(fn, items, num_workers=num_workers, on_done=on_done)

    def serve(
        self, factory: Callable[[], Callable[[list], list]], *, max_batch: int = 64, max_wait_ms: float = 2.0
    ) -> Any:
        """A batching actor on the trial's GPUs (``ablations.serve``), for a ``with`` block."""
        from ablations.serve import serve

        return serve(factory, num_gpus=self._task.gpus, max_batch=max_batch, max_wait_ms=max_wait_ms)

    def map_batches(
        self,
        fn_class: type,
        *,
        dataset: Path,
        fn_kwargs: Mapping[str, Any],
        columns: list[str],
        rows_per_batch: int = 64,
        num_workers: int | None = None,
    ) -> list[dict[str, Any]]:
        """Stream a Parquet dataset directory through a pool of ``fn_class`` workers (Ray Data)."""
        from ablations.batches import map_batches

        return map_batches(
            fn_class,
            dataset=dataset,
            fn_kwargs=fn_kwargs,
            columns=columns,
            reserved_cpus=self._task.reserved_cpus,
            rows_per_batch=rows_per_batch,
            num_workers=num_workers,
        )

    def record_pool(self, stats: PoolStats) -> None:
        """Log one pool's throughput and utilisation, stepped by the pool's number in this attempt."""
        self.pool_stats.append(stats)
        self.log_metrics(stats.metrics(), step=self._maps)
        self._maps += 1

    def log_model(self, model: Any, *, name: str, **kwargs: Any) -> str:
        """Log a torch model to this trial's run (``mlflow.pytorch.log_model(..., name=name)``); its URI. The
        driver registers it when the sweep ends; defaults and ``signature`` as ``ablations.modellog`` says."""
        return log_torch_model(client=self._client, run_id=self.run_id, model=model, name=name, **kwargs)

    def close(self) -> None:
        if self._system:
            self._system.stop()
        with contextlib.suppress(Exception):  # best effort: run_trial flushes (and raises) before it closes
            self._runlog.close()
        shutil.rmtree(self._workdir, ignore_errors=True)


def run_trial(task: TrialTask, *, context: Callable[[TrialTask], TrialContext] | None = None) -> dict[str, Any]:
    """Worker side of a trial: log its params, call the step, log and return its (JSON-checked) result.

    ``context`` makes the step's ctx (default: a ``TrialContext`` whose ``map`` uses an actor pool, as in a
    Ray worker); a runner that lends the step more (the cell service's booked jobs) passes its own."""
    fn = import_step(task.step)
    # A reused worker may have served another sweep: MLflow's fluent API, if a step uses it, goes here.
    os.environ["MLFLOW_TRACKING_URI"] = task.tracking_uri
    ctx = TrialContext(task, pooled=True) if context is None else context(task)
    started = time.time()
    ctx._client.set_tag(task.run_id, TAG_STEP_STARTED, str(int(started * 1000)))
    if task.logged_params:
        ctx.log_params(task.logged_params)
    sync = None
    if task.sync_checkpoints:
        sync = CheckpointSync(client=ctx._client, run_id=task.run_id, directory=ctx.checkpoint_dir)
        sync.restore()
        sync.start()
    try:
        result = fn(ctx, **task.params)
        ctx.flush_logs()  # a trial whose metrics did not reach the server fails, as when they were sent at once
    except BaseException:
        with contextlib.suppress(Exception):  # the curve up to the failure, for whoever reads why it failed
            ctx.flush_logs()
        if sync is not None:
            with contextlib.suppress(Exception):  # the step's error matters more than a failed upload
                sync.push()
        raise
    finally:
        if sync is not None:
            sync.stop()
        ctx.close()
    if not isinstance(result, Mapping):
        raise TypeError(f"{task.step} returned {type(result).__name__}; a step returns a dict (its result)")
    try:
        clean = json.loads(json.dumps(dict(result), allow_nan=True))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{task.step} returned a result that is not JSON-able: {e}") from None
    step_s = time.time() - started
    log_metrics(ctx._client, task.run_id, {STEP_SECONDS: step_s})
    # Before the driver marks the run FINISHED: a FINISHED run always has its result.json.
    try:
        log_result(ctx._client, task.run_id, clean)
    except ArtifactRejected as e:
        # The trial fails (a FINISHED run has its result.json), but what the step computed is kept.
        kept = ctx._root / "results" / f"{task.run_id}.json"
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(clean, indent=1))
        raise ArtifactRejected(f"{e}; the step's result is kept in {kept}") from None
    return {"result": clean, "episodes": ctx.episodes, "step_s": step_s}
