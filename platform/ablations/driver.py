"""The sweep driver's launch/wait loop over one plan: Ray tasks in, MLflow statuses out.

Each ready trial (upstreams done, under its stage's ``max_concurrent``) gets its child run and then its
Ray task, with the stage's resources and retry policy. The worker logs the run's params, ``result.json``
and the digests of its artifacts (``ablations.manifest``); the driver sets the terminal status when the
task returns, so a run's status is the truth about its trial. A failed trial skips its dependants
(KILLED, tag ``ablations.skipped_because``). If the loop itself is interrupted, running tasks are
cancelled and their runs marked KILLED.
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Any

import ray
from mlflow import MlflowClient

from ablations.context import run_trial
from ablations.environment import TAG_ENV, environment_digest
from ablations.gitinfo import GitInfo
from ablations.manifest import write_manifest
from ablations.plan import Plan, Trial
from ablations.progress import SweepProgress
from ablations.runconfig import trial_params
from ablations.spec import resolve_exception
from ablations.track import (
    FAILED,
    FINISHED,
    MLFLOW_GIT,
    PENDING,
    REUSED,
    SKIPPED,
    TAG_DRIVER,
    TAG_GIT,
    TAG_GIT_DIRTY,
    TAG_SCALE,
    TAG_SWEEP,
    Tracker,
    TrialRecord,
)
from ablations.trialprogress import ProgressPoller
from ablations.trialtask import TrialTask, cpus_for
from ablations.upstream import UpstreamInfo


@ray.remote
def _trial_task(task: TrialTask) -> dict[str, Any]:
    out = run_trial(task)
    # In the worker that uploaded the artifacts (their digests are this process's), before the driver
    # marks the run FINISHED: a later sweep reuses the run only if they still match (ablations.reuse).
    write_manifest(client=MlflowClient(tracking_uri=task.tracking_uri), run_id=task.run_id)
    return out


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
PROGRESS_POLL_S = 5.0
"""Seconds between two reads of the running trials' progress (one search of the tracking server each)."""


def failure_text(error: BaseException) -> str:
    """Plain text of a failed task: the worker-side traceback for a step's exception, Ray's account else."""
    text = _ANSI.sub("", str(error)).strip()
    if isinstance(error, ray.exceptions.RayTaskError):
        # Ray renders the worker traceback with its own "ray::task() (pid, ip)" header line.
        return f"Traceback (most recent call last), in the Ray worker:\n{text}"
    return f"{type(error).__name__}: {text}"


class Driver:
    """The launch/wait loop over one plan."""

    def __init__(
        self,
        *,
        plan: Plan,
        tracker: Tracker,
        experiment_id: str,
        parent_id: str,
        records: dict[str, TrialRecord],
        progress: SweepProgress,
        git: GitInfo,
        runs_root: Path,
        sync_checkpoints: bool = False,
        forced: frozenset[str] = frozenset(),
        driver_tag: str = "",
    ) -> None:
        """``forced``: the stages ``--force`` reruns; their trials start from empty checkpoint dirs.
        ``driver_tag``: this driver (``ablations.sweeplock.DriverId``) on every run it creates, so that a
        later driver marks a run it left RUNNING as KILLED only once this driver is proven dead."""
        self.plan, self.tracker, self.exp, self.parent = plan, tracker, experiment_id, parent_id
        self.records, self.progress, self.git, self.runs_root = records, progress, git, runs_root
        self.sync_checkpoints, self.forced, self.driver_tag = sync_checkpoints, forced, driver_tag
        self.running: dict[ray.ObjectRef, str] = {}
        self.ran = 0
        self._poller: ProgressPoller | None = None

    def _upstream_info(self, trial: Trial) -> dict[str, UpstreamInfo]:
        out = {}
        for stage, key in trial.upstream.items():  # a needed stage's name, or a gathered trial's
            rec, up = self.records[key], self.plan[key]
            out[stage] = UpstreamInfo(
                stage=up.stage,
                key=key,
                run_id=rec.run_id or "",
                params=up.logged_params,
                result=rec.result or {},
                name=up.name,
            )
        return out

    def _child(self, trial: Trial, *, worker_logs_params: bool = False) -> str:
        return self.tracker.create_trial_run(
            experiment_id=self.exp,
            parent_id=self.parent,
            record=self.records[trial.key],
            params=None if worker_logs_params else trial_params(trial, study=self.plan.study),
            tags={
                TAG_SWEEP: self.plan.study.name,
                TAG_SCALE: trial.scale,
                MLFLOW_GIT: self.git.commit_tag,
                TAG_GIT: self.git.commit_tag,
                TAG_GIT_DIRTY: str(self.git.dirty).lower(),
                TAG_DRIVER: self.driver_tag,
                TAG_ENV: environment_digest(),
            },
            upstream=dict(trial.upstream),
            upstream_runs={s: self.records[k].run_id or "" for s, k in trial.upstream.items()},
        )

    def _launch(self, trial: Trial) -> None:
        stage = self.plan.study.stages[trial.stage]
        rec = self.records[trial.key]
        # The worker logs the params and result.json: the driver's serial part is two requests a trial.
        rec.run_id = self._child(trial, worker_logs_params=True)
        task = TrialTask(
            key=trial.key,
            stage=trial.stage,
            step=trial.step,
            params=dict(trial.params),
            seed=trial.seed,
            scale=trial.scale,
            cpus=cpus_for(stage.resources.cpus),
            run_id=rec.run_id,
            tracking_uri=self.tracker.uri,
            runs_root=str(self.runs_root),
            upstream=self._upstream_info(trial),
            # The whole config (own, inherited grid values, scale.*): what MLflow's compare needs; no key sees it.
            logged_params=trial_params(trial, study=self.plan.study),
            reserved_cpus=stage.resources.cpus,
            gpus=stage.resources.gpus,
            actors=stage.resources.actors,
            sync_checkpoints=self.sync_checkpoints,
            # A forced trial must recompute, not resume from the old run's last checkpoint.
            fresh_checkpoint=trial.stage in self.forced,
        )
        retry_exc = [resolve_exception(n) for n in stage.retry_exceptions]
        ref = _trial_task.options(
            num_cpus=stage.resources.cpus,
            num_gpus=stage.resources.gpus,
            resources=dict(stage.resources.custom) or None,
            max_retries=stage.retries,
            retry_exceptions=retry_exc or False,
            name=trial.name,
        ).remote(task)
        self.running[ref] = trial.key
        self.ran += 1
        self.progress.started(trial.key)

    def _skip(self, trial: Trial, because: str) -> None:
        rec = self.records[trial.key]
        rec.status, rec.skipped_because = SKIPPED, because
        rec.run_id = self._child(trial)
        self.tracker.skip_trial(rec.run_id, because=because)
        self.progress.ended(trial.key)

    def _settle(self, ref: ray.ObjectRef) -> None:
        key = self.running.pop(ref)
        rec = self.records[key]
        try:
            out = ray.get(ref)
        except Exception as e:  # noqa: BLE001 - any failure of a trial is recorded, not raised
            text = failure_text(e)
            rec.status = FAILED
            rec.error = next((ln for ln in text.strip().splitlines()[::-1] if ln.strip()), type(e).__name__)
            kept = self.tracker.fail_trial(rec.run_id or "", error=f"{rec.name} failed (trial key {key})\n\n{text}")
            rec.error_file = str(kept) if kept else None
        else:
            rec.status, rec.result, rec.episodes = FINISHED, out["result"], int(out["episodes"])
            rec.step_s = out.get("step_s")
            self.tracker.finish_trial(rec.run_id or "", result=None)  # the worker logged result.json
        self.progress.ended(key)

    def _poll_progress(self) -> None:
        """Show how far each running trial's step is (its ``ctx.report_progress``), as last read."""
        if not self.running:
            return
        if self._poller is None:  # started with the first trial: a sweep that reuses everything polls nothing
            self._poller = ProgressPoller(
                self.tracker.client, experiment_id=self.exp, parent_id=self.parent, interval_s=PROGRESS_POLL_S
            )
        found = self._poller.latest()
        keys = {self.records[k].run_id: k for k in self.running.values()}
        self.progress.trial_progress({keys[run_id]: p for run_id, p in found.items() if run_id in keys})

    def _ready(self) -> list[Trial]:
        busy: dict[str, int] = {}
        for key in self.running.values():
            busy[self.plan[key].stage] = busy.get(self.plan[key].stage, 0) + 1
        ready = []
        for trial in self.plan:
            if self.records[trial.key].status != PENDING:
                continue
            ups = [self.records[k] for k in trial.upstream.values()]
            bad = [u.name for u in ups if u.status in (FAILED, SKIPPED)]
            if bad:
                self._skip(trial, because=", ".join(bad))
                continue
            if all(u.status in (FINISHED, REUSED) for u in ups):
                limit = self.plan.study.stages[trial.stage].max_concurrent
                if limit is None or busy.get(trial.stage, 0) < limit:
                    busy[trial.stage] = busy.get(trial.stage, 0) + 1
                    ready.append(trial)
        return ready

    def run(self) -> None:
        try:
            while True:
                for trial in self._ready():
                    self._launch(trial)
                if not self.running:
                    return
                done, _ = ray.wait(list(self.running), num_returns=1, timeout=1.0)
                for ref in done:
                    self._settle(ref)
                self._poll_progress()
                self.progress.refresh()
        except BaseException:
            # Interrupted (Ctrl-C) or the driver broke: stop the work and leave no run RUNNING.
            for ref, key in list(self.running.items()):
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
                rec = self.records[key]
                rec.status = FAILED
                if rec.run_id:
                    with contextlib.suppress(Exception):
                        self.tracker.fail_trial(
                            rec.run_id, error="interrupted: the sweep driver stopped", status="KILLED"
                        )
            raise
        finally:
            if self._poller is not None:
                self._poller.stop()
