"""Run a study's plan on Ray, tracked in MLflow: reuse what is finished, run what is ready, report.

The driver (this process) owns the bookkeeping: it opens the sweep's parent run, looks up a FINISHED run
for every trial key (reused, not rerun, if ``ablations.reuse`` verifies it), and hands the rest to
``ablations.driver``, which creates each child run before launching its Ray task and sets its terminal
status when the task returns. Trials start as soon as their upstreams are done, within each stage's
``max_concurrent``; a failed trial skips its dependants and nothing else.

Faults: a lost worker is retried by Ray (``max_retries``), as are the exceptions a stage lists
(``retry_exceptions``); a retry finds the attempt's ``checkpoint_dir`` (keyed by trial key; on a
multi-node cluster mirrored to the run by ``ablations.checkpoints``) and resumes. ``--force`` trials get a
new run whose first attempt empties that dir, so a forced stage recomputes instead of resuming the old
run's last checkpoint. A tracking server that refuses artifacts fails the trial at once (``ablations.track``).
One driver per sweep and runs dir runs at a time (``ablations.sweeplock``): a second one is refused with
the holder's pid and host. SIGTERM ends a sweep as Ctrl-C does (KeyboardInterrupt: running trials
cancelled, their runs and the parent KILLED), also after ``ray.init``, which installs its own handler. A
driver that is killed (``kill -9``) leaves child runs RUNNING: the next run of the same command marks them
KILLED once their driver is proven dead (tag ``ablations.error`` says why) and runs those trials again,
so no run stays RUNNING and every trial ends with exactly one FINISHED run. Where trials run (local Ray,
or a cluster that gets this checkout shipped to it) is ``ablations.runtime``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from ablations.driver import Driver
from ablations.environment import ENVIRONMENT_ARTIFACT, TAG_ENV, environment_digest, environment_text
from ablations.gitinfo import git_info
from ablations.plan import build_plan
from ablations.pool import cluster_cpus
from ablations.progress import Summary, SweepProgress, build_summary, print_summary
from ablations.registry import register_sweep_models
from ablations.reuse import reuse_finished
from ablations.runtime import (
    alive_nodes,
    check_ray_address,
    check_tracking,
    infeasible,
    needs_of,
    ray_runtime,
    sigterm_kept,
)
from ablations.spec import Study
from ablations.sweeplock import DriverId, LockHeld, describe, proven_dead, sweep_lock, this_driver
from ablations.track import (
    FAILED,
    MLFLOW_GIT,
    PENDING,
    REUSED,
    SKIPPED,
    TAG_GIT,
    TAG_GIT_DIRTY,
    TAG_SCALE,
    TAG_SUMMARY,
    ArtifactRejected,
    Tracker,
    TrialRecord,
    quiet_mlflow,
)


class SweepError(RuntimeError):
    """A sweep that cannot start as asked (unknown ``--force`` stage, resources no node has, ...)."""


class SweepBusy(SweepError):
    """Another live driver runs this sweep on this runs dir (the message names its pid and host)."""


@dataclass
class SweepOutcome:
    """What a sweep did, for the CLI to print and tests to check."""

    exit_code: int
    """0 if every trial finished or was reused, 1 if any failed."""
    parent_run_id: str
    experiment_id: str
    summary: Summary
    records: list[TrialRecord]
    reused: int
    ran: int
    failed: list[TrialRecord] = field(default_factory=list)
    skipped: list[TrialRecord] = field(default_factory=list)
    upload_error: str | None = None
    """The first upload the tracking server refused (a read-only or full store), if any."""


def forced_stages(study: Study, force: Iterable[str]) -> set[str]:
    """The ``--force`` stages and everything downstream of them."""
    out: set[str] = set()
    for stage in force:
        if stage not in study.stages:
            raise SweepError(f"--force {stage!r}: no such stage in {study.path}; stages are: {', '.join(study.stages)}")
        out |= study.downstream(stage)
    return out


def _needs_of(study: Study, stage: str) -> dict[str, float]:
    r = study.stages[stage].resources
    return needs_of(cpus=r.cpus, gpus=r.gpus, custom=r.custom)


def infeasible_stages(study: Study, stages: Iterable[str]) -> list[str]:
    """Stages whose per-trial resources no alive Ray node has, or whose pool asks for more actors (one
    CPU each) than the cluster has CPUs (one line each)."""
    problems = infeasible({f"stage {s!r} (per trial)": _needs_of(study, s) for s in stages})
    total = cluster_cpus()
    for s in stages:
        actors = study.stages[s].resources.actors
        if isinstance(actors, int) and actors > total:
            problems.append(
                f"stage {s!r}: resources.actors={actors} needs {actors} CPUs, one per pool actor; "
                f"the cluster has {total}"
            )
    return problems


def run_sweep(
    study: Study,
    *,
    tracking_uri: str,
    runs_root: Path,
    scale: str | None = None,
    force: Iterable[str] = (),
    address: str | None = None,
    console: Console | None = None,
) -> SweepOutcome:
    """Run (or resume) ``study``; ``console`` gets the live display. Ray is only started if a trial
    has to run (a fully finished sweep just reads its results back). ``SweepBusy`` if another live driver
    runs the same sweep on ``runs_root``."""
    runs_root = Path(runs_root).resolve()
    me = this_driver(runs_root)
    try:
        with sweep_lock(runs_root=runs_root, sweep=study.name, me=me) as taken_over, sigterm_kept() as after_ray_init:
            return _run_locked(
                study,
                tracking_uri=tracking_uri,
                runs_root=runs_root,
                scale=scale,
                force=force,
                address=address,
                console=console or Console(),
                me=me,
                taken_over=taken_over,
                after_ray_init=after_ray_init,
            )
    except LockHeld as e:
        raise SweepBusy(str(e)) from None


def _run_locked(
    study: Study,
    *,
    tracking_uri: str,
    runs_root: Path,
    scale: str | None,
    force: Iterable[str],
    address: str | None,
    console: Console,
    me: DriverId,
    taken_over: dict,
    after_ray_init: Callable[[], None],
) -> SweepOutcome:
    quiet_mlflow()
    # Before any run exists or Ray starts: an unreachable server or cluster is one clear line.
    check_tracking(tracking_uri)
    check_ray_address(address or os.environ.get("RAY_ADDRESS"))
    plan = build_plan(study, scale=scale)
    forced = forced_stages(study, force)
    git = git_info(study.path)
    tracker = Tracker(tracking_uri, local_dir=runs_root)
    records = {t.key: TrialRecord(key=t.key, stage=t.stage, name=t.name, labels=dict(t.labels)) for t in plan}
    notes = reuse_finished(plan=plan, tracker=tracker, records=records, forced=forced)
    reused = sum(r.status == REUSED for r in records.values())
    to_run = sorted({t.stage for t in plan if records[t.key].status == PENDING})

    with contextlib.ExitStack() as stack:
        problems: list[str] = []
        sync_checkpoints = False
        if to_run:
            runtime = ray_runtime(address=address, tracking_uri=tracking_uri, project_root=git.root or Path.cwd())
            started_here = stack.enter_context(runtime)
            after_ray_init()
            problems = infeasible_stages(study, to_run)
            if problems and started_here:
                raise SweepError("; ".join(problems))
            # A retry may land on another node only on a cluster: mirror checkpoints to the runs there.
            sync_checkpoints = bool(address or os.environ.get("RAY_ADDRESS")) or len(alive_nodes()) > 1
        experiment_id = tracker.experiment_id(study.name) or ""
        parent_id, reopened = tracker.open_parent(
            experiment_id=experiment_id,
            sweep=study.name,
            spec_hash=plan.spec_hash,
            tags={
                TAG_SCALE: plan.scale,
                MLFLOW_GIT: git.commit_tag,
                TAG_GIT: git.commit_tag,
                TAG_GIT_DIRTY: str(git.dirty).lower(),
                TAG_SUMMARY: json.dumps(list(study.summary)),
                "mlflow.note.content": study.description,
                "ablations.study_file": str(study.path),
                TAG_ENV: environment_digest(),
            },
        )
        stale, spared = tracker.kill_stale_children(
            parent_id, experiment_id, proven_dead=lambda tag: proven_dead(tag, me=me)
        )
        try:
            tracker.write_trials(parent_id, records.values())
            tracker.client.log_text(parent_id, environment_text(), ENVIRONMENT_ARTIFACT)
        except ArtifactRejected as e:
            # Every trial would fail at its first upload: stop now, one message, no run left RUNNING.
            tracker.fail_parent(parent_id, error=str(e))
            raise ArtifactRejected(f"{e}. No trial was started; the sweep's parent run {parent_id} is FAILED") from None
        console.print(
            f"[bold]{escape(study.name)}[/] ({plan.scale}): {len(plan)} trials, reused {reused} finished trials"
            + (f", {stale} left running by a stopped driver will rerun" if stale else "")
            + f"; parent run {parent_id}"
            + (" (reopened)" if reopened else "")
        )
        for line in notes.refused:
            console.print(f"[yellow]warning:[/] {escape(line)}")
        if notes.legacy:
            console.print(
                f"{notes.legacy} reused runs finished before content digests were logged: their artifacts "
                "were not verified (--force STAGE recomputes a stage)"
            )
        if taken_over.get("pid"):
            console.print(f"took over the sweep's lock from {escape(describe(taken_over))}, which is no longer running")
        if spared:
            console.print(
                f"[yellow]warning:[/] {len(spared)} runs RUNNING under another driver that may be alive "
                "(on another runs dir or host) were left as they are"
            )
        for p in problems:
            console.print(f"[yellow]warning:[/] {escape(p)} (waiting for the cluster to provide it)")

        progress = SweepProgress(list(records.values()), stages=study.topological(), console=console)
        driver = Driver(
            plan=plan,
            tracker=tracker,
            experiment_id=experiment_id,
            parent_id=parent_id,
            records=records,
            progress=progress,
            git=git,
            runs_root=runs_root,
            sync_checkpoints=sync_checkpoints,
            forced=frozenset(forced),
            driver_tag=me.tag(),
        )
        status = "KILLED"
        try:
            with progress:
                driver.run()
            status = "FAILED" if any(r.status == FAILED for r in records.values()) else "FINISHED"
        finally:
            tracker.close_parent(parent_id, status=status, records=records.values())
        register_sweep_models(
            tracker,
            study=study.name,
            records=records.values(),
            console=console,
            steps=[stage.step for stage in study.stages.values()],
        )

    ordered = [records[t.key] for t in plan]
    failed = [r for r in ordered if r.status == FAILED]
    return SweepOutcome(
        exit_code=1 if failed or tracker.upload_error else 0,
        parent_run_id=parent_id,
        experiment_id=experiment_id,
        summary=build_summary(study.summary, ordered),
        records=ordered,
        reused=reused,
        ran=driver.ran,
        failed=failed,
        skipped=[r for r in ordered if r.status == SKIPPED],
        upload_error=tracker.upload_error,
    )


def report(
    console: Console, outcome: SweepOutcome, *, sweep: str, browse: str = "ablations ui", where: str = ""
) -> None:
    """The end-of-sweep text: tables, counts, failures, and how to browse and replay; ``where`` (e.g.
    `` --runs-dir X``) is added to the commands so that they find these runs."""
    print_summary(console, outcome.summary)
    console.print(
        f"reused {outcome.reused} finished trials, ran {outcome.ran}, "
        f"failed {len(outcome.failed)}, skipped {len(outcome.skipped)}"
    )
    for r in outcome.failed:
        where_error = f"error in {r.error_file}" if r.error_file else "artifact error.txt"
        console.print(f"[red]failed:[/] {escape(r.name)}: {escape(r.error or '')}  (run {r.run_id}, {where_error})")
    for r in outcome.skipped:
        console.print(f"[yellow]skipped:[/] {escape(r.name)} because {escape(r.skipped_because or '')} failed")
    if outcome.upload_error:
        console.print(f"[red]error:[/] the tracking server refused to store artifacts: {escape(outcome.upload_error)}")
    console.print(f"parent run: {outcome.parent_run_id}  (experiment {sweep})")
    console.print(f"browse:  {browse}")
    console.print(f"compare: ablations runs {sweep}{where}")
    if outcome.summary.replay_run_id:
        console.print(f"replay:  ablations replay {outcome.summary.replay_run_id}{where}")
