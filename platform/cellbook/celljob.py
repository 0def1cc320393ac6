"""Booked slots become jobs: the scheduler that runs each booking in its slot, and the job's ``ctx``.

A booking names a study the cell service knows (a study file with one stage whose step drives the
cell), the models to judge (MLflow run ids or registered models ``models:/NAME@ALIAS``, as ``name=REF``
or bare) and the job's budget in all. When its slot begins the scheduler marks it running, reopens the
job's one MLflow run (tag ``ablations.cell_job``; a job spans its owner's slots; its first slot makes it),
fetches the model files from MLflow and runs the step through the core's trial runner
(``ablations.context.run_trial``, as a sweep trial runs) with a ``CellJobContext``: a trial context plus
``cell`` (the hardware actor) and ``keep_going``, which records progress in the slot book and answers False
once the slot is about to end or was cancelled. The booking ends ``done``, ``interrupted`` (resumable) or,
cancelled while it ran, ``cancelled``. A step that raises (a cell fault it did not handle, a lost actor)
also leaves the booking interrupted; what it measured stays in its ledger under the job's checkpoint
directory.

A job's models are pinned when its first slot starts: each alias is resolved to its run then, and the job
run's params hold the runs (``model_runs.NAME``) and the references as booked (``model_refs.NAME``), which no
later slot can rewrite (MLflow params are write-once). Every later slot judges those runs (``job_models``)
and reads the alias only to say, in the job run's tag ``ablations.cell_pinned.NAME`` and the service log,
that it names another run now: a moved alias never changes a running job, so its ledger holds one model's
picks under each name. A later booking naming a model the job did not start with is refused at its slot.

What a cell step agrees to, and all this module knows of it: it takes the models' files as
``model_paths`` (``CELL_MODELS``); its keyword parameters that the stage leaves unset are its budget
(``budget_names``), and a booking's budget entries are passed to them; it reports its job's totals so
far as ``ctx.keep_going(**totals)``, in names of its own; it returns its result, with ``status: "done"``
once the job is finished and ``fault`` where a cell fault stopped it, and its entries under the names it
reported progress by are its final totals.
"""

from __future__ import annotations

import inspect
import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

from ablations.context import TrialContext, run_trial
from ablations.registry import MODELS_SCHEME, UnknownModel, parse_alias_ref, resolve_alias
from ablations.spec import Study, import_step
from ablations.track import TAG_EPISODES, TAG_ERROR, TAG_ROLE, TAG_STAGE, Tracker, log_params
from ablations.trialtask import TrialTask
from ablations.upstream import UpstreamInfo, UpstreamRun
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from cellbook.cell import describe_error
from cellbook.cellconfig import MODEL_ARTIFACT
from cellbook.remotecell import RemoteCell
from cellbook.slotbook import Booking, BookingRefused, SlotBook

TAG_JOB = "ablations.cell_job"
TAG_OWNER = "ablations.cell_owner"
TAG_STATE = "ablations.cell_state"
TAG_PINNED = "ablations.cell_pinned"
"""Prefix of the tags a later slot sets on its job's run for each booked alias that names another run now:
``ablations.cell_pinned.NAME`` = which booking saw it, what the alias names now and the pinned run it judged."""
MODEL_RUNS, MODEL_REFS = "model_runs", "model_refs"
log = logging.getLogger("cellbook.cell")


def parse_model_ref(ref: str) -> tuple[str | None, str]:
    """``name=RUN_ID`` or ``name=models:/NAME@ALIAS`` -> (name, run id or reference); bare -> (None, it)."""
    name, sep, run_id = ref.partition("=")
    return (name.strip(), run_id.strip()) if sep else (None, ref.strip())


def resolve_models(client: MlflowClient, models: Sequence[str], *, artifact: str) -> dict[str, str]:
    """Model name -> run id, each run checked on the tracking server to exist and hold ``artifact``;
    refused with reason ``unknown_model`` otherwise. A registered model ``models:/NAME@ALIAS`` is the run of
    the version its alias names now (``ablations.registry``). A bare one is named by its run's stage tag."""
    out: dict[str, str] = {}
    folder, _, file = artifact.rpartition("/")
    for i, ref in enumerate(models):
        name, run_id = parse_model_ref(ref)
        if run_id.startswith(MODELS_SCHEME):
            try:
                run_id = str(resolve_alias(client, run_id, field=f"models[{i}]").run_id)
            except UnknownModel as e:
                raise BookingRefused("unknown_model", str(e)) from None
        try:
            run = client.get_run(run_id)
        except MlflowException:
            raise BookingRefused(
                "unknown_model", f"model {ref!r}: no MLflow run {run_id!r} on the tracking server"
            ) from None
        listed = {f.path for f in client.list_artifacts(run_id, folder or None)}
        if artifact not in listed:
            raise BookingRefused(
                "unknown_model",
                f"model {ref!r}: run {run_id} has no model file {artifact!r} "
                f"(it has {sorted(listed) or 'nothing'} there)",
            )
        name = name or run.data.tags.get(TAG_STAGE) or run.info.run_name or run_id[:8]
        if name in out:
            raise BookingRefused(
                "bad_request", f"model name {name!r} is given twice; write name=RUN_ID to tell them apart"
            )
        out[name] = run_id
    return out


def _prefixed(params: Mapping[str, str], prefix: str) -> dict[str, str]:
    return {k[len(prefix) + 1 :]: v for k, v in params.items() if k.startswith(f"{prefix}.")}


def _reference(ref: str) -> str:
    """A booked model's reference as the job records it: an alias by the alias rule (``@f0.5`` is ``@f0_5``)."""
    parsed = parse_alias_ref(ref)
    return parsed.uri if parsed is not None else ref


def _names_now(client: MlflowClient, ref: str, *, where: str) -> tuple[str | None, str]:
    """The run an alias names now (None where it names none), and that in words."""
    try:
        version = resolve_alias(client, ref, field=where)
    except UnknownModel as e:
        return None, f"no run ({e})"
    return str(version.run_id), f"run {version.run_id} (version {version.version})"


def job_models(
    client: MlflowClient, params: Mapping[str, str], models: Sequence[str], *, artifact: str
) -> tuple[dict[str, str], dict[str, str]]:
    """A later slot's models: each booked model -> the run its job pinned (the job run's ``params``,
    ``model_runs.NAME``, found by the name given or by the reference it was booked as); and, by name, a note
    for each alias that names another run now. Refused (``bad_request``) for a model the job did not start with."""
    pinned, refs = _prefixed(params, MODEL_RUNS), _prefixed(params, MODEL_REFS)
    out: dict[str, str] = {}
    moved: dict[str, str] = {}
    for i, booked in enumerate(models):
        name, ref = parse_model_ref(booked)
        ref, alias = _reference(ref), ref.startswith(MODELS_SCHEME)
        if name is None:  # bare: the name the job's first slot gave this reference
            name = next((n for n, r in pinned.items() if refs.get(n, r) == ref), None)
        if name is None:  # an alias of a job pinned before its references were recorded: the name of its run
            name = next(iter(resolve_models(client, [booked], artifact=artifact)))
        if name not in pinned or refs.get(name, ref if alias else pinned[name]) != ref:
            was = ", ".join(f"{n}={refs.get(n, r)}" for n, r in pinned.items())
            raise BookingRefused(
                "bad_request",
                f"models[{i}]={booked!r}: this job judges {was}, pinned when its first slot started; "
                "book a new job to judge another model",
            )
        if alias:
            now, said = _names_now(client, ref, where=f"models[{i}]")
            if now != pinned[name]:
                moved[name] = f"{ref} names {said} now; judged run {pinned[name]}, pinned at the job's first slot"
        out[name] = pinned[name]
    return out, moved


CELL_MODELS = "model_paths"
"""The keyword by which a cell step takes the booked models' files (name -> local path, in booking order)."""


def budget_names(study: Study) -> tuple[str, ...]:
    """The budget a study's cell step declares: its keyword parameters that the stage's params leave unset
    (beside ``CELL_MODELS``), in signature order; a booking's budget entries are passed to them."""
    stage = next(iter(study.stages.values()))
    params = list(inspect.signature(import_step(stage.step)).parameters.values())[1:]  # the first is ctx
    kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return tuple(p.name for p in params if p.kind in kinds and p.name not in stage.params and p.name != CELL_MODELS)


def check_budget_names(study: Study, budget: Mapping[str, int]) -> None:
    """Refuse a budget entry the study's step does not declare, naming the entry and what is allowed."""
    allowed = budget_names(study)
    for name, amount in budget.items():
        if name not in allowed:
            raise BookingRefused(
                "bad_quantity",
                f"budget.{name}={amount!r}: study {study.name!r}'s step takes no such "
                f"budget; it takes {', '.join(allowed) or 'none'}",
            )


class CellJobContext(TrialContext):
    """A trial context that also lends the cell and knows when its slot ends."""

    def __init__(self, task: TrialTask, *, cell: RemoteCell, keep_going: Callable[[Mapping[str, int]], bool]) -> None:
        super().__init__(task)
        self._cell = cell
        self._keep_going = keep_going
        # the job's run collects episodes over several slots: count on from what earlier slots logged
        self.episodes = int(self._client.get_run(task.run_id).data.tags.get(TAG_EPISODES, "0"))

    @property
    def cell(self) -> RemoteCell:
        return self._cell

    def keep_going(self, **progress: int) -> bool:
        """Called by the step between units of work with its job's totals so far, in its own names (e.g.
        ``picks_done=12``): the slot book records them; False once the slot is about to end or was cancelled."""
        return self._keep_going(progress)


@dataclass
class JobOutcome:
    """What one slot of a job did."""

    booking_id: int
    job_id: str
    state: str
    """The booking's state afterwards: ``done``, ``interrupted`` or ``cancelled``."""
    result: Mapping[str, Any] | None
    error: str | None
    run_id: str | None
    models: Mapping[str, str] = field(default_factory=dict)
    """The runs the slot judged (name -> run id); empty where it stopped before its models were known."""


class _SlotProgress:
    """This slot's share of the job's totals the step reports: its totals less what the other slots recorded."""

    def __init__(self, booking: Booking, job_progress: Mapping[str, int]) -> None:
        self.others = {k: v - booking.progress.get(k, 0) for k, v in job_progress.items()}
        self.mine = dict(booking.progress)

    def update(self, totals: Mapping[str, Any]) -> dict[str, int]:
        for key, total in totals.items():
            if isinstance(total, int) and not isinstance(total, bool):
                self.mine[key] = max(total - self.others.get(key, 0), self.mine.get(key, 0), 0)
        return dict(self.mine)

    def final(self, result: Mapping[str, Any]) -> dict[str, int]:
        """The result's entries under the names the step reported progress by are its final totals."""
        return self.update({k: result[k] for k in self.mine if k in result})


class JobRunner:
    """Runs bookings on the cell: ``run(booking)`` for one, ``serve(stop_event)`` for every slot as it comes."""

    def __init__(
        self,
        *,
        book: SlotBook,
        cell: RemoteCell,
        studies: Mapping[str, Study],
        tracking_uri: str,
        runs_root: Path,
        model_artifact: str = MODEL_ARTIFACT,
        stop_margin: timedelta = timedelta(seconds=30),
        cpus: int = 1,
    ) -> None:
        self.book, self.cell, self.studies = book, cell, dict(studies)
        self.tracking_uri, self.runs_root = tracking_uri, Path(runs_root)
        self.model_artifact, self.stop_margin, self.cpus = model_artifact, stop_margin, cpus
        self.tracker = Tracker(tracking_uri)
        self.current: Booking | None = None
        self.outcomes: list[JobOutcome] = []
        self._stopping = threading.Event()

    # ------------------------------------------------------------------ the scheduler

    def serve(self, stop: threading.Event, *, poll_s: float = 0.5) -> None:
        """Until ``stop`` is set: start the booking whose slot has begun; between jobs, expire stale ones."""
        while not stop.is_set():
            try:
                self.book.expire()  # a slot left running by a service that died is interrupted, resumable
                active = self.book.active()
                if active is not None and active.state == "booked":
                    self.run(active, stop=stop)
                    continue
            except Exception:  # noqa: BLE001 - the scheduler outlives one bad booking; the error is logged
                log.exception("cell scheduler")
            stop.wait(poll_s)

    # ------------------------------------------------------------------ one slot of a job

    def run(self, booking: Booking, *, stop: threading.Event | None = None) -> JobOutcome:
        stop = stop or self._stopping
        booking = self.book.start_run(booking.id, by=booking.owner)
        self.current = booking
        progress = _SlotProgress(booking, self.book.job(booking.job_id).progress)
        run_id: str | None = None
        models: dict[str, str] = {}
        result: Mapping[str, Any] | None = None
        error: str | None = None

        def keep_going(totals: Mapping[str, int]) -> bool:
            try:
                self.book.record_progress(booking.id, progress=progress.update(totals))
            except BookingRefused:  # cancelled while running: stop here; end_run keeps what was done
                return False
            return not stop.is_set() and not self.book.should_stop(booking.id, margin=self.stop_margin)

        try:
            study = self.studies.get(booking.study)
            if study is None:  # booked while the service ran another config: the slot ends, the job waits
                raise BookingRefused(
                    "unknown_study",
                    f"booking {booking.id} names study {booking.study!r}; this cell runs: {sorted(self.studies)}",
                )
            check_budget_names(study, booking.budget)
            stage = next(iter(study.stages.values()))
            run_id, models = self._job_run(study.name, stage.name, booking)
            paths = {
                name: str(
                    UpstreamRun(
                        UpstreamInfo(stage=name, key=rid, run_id=rid, params={}, result={}),
                        tracking_uri=self.tracking_uri,
                        cache_root=self.runs_root / "cache",
                    ).artifact(self.model_artifact)
                )
                for name, rid in models.items()
            }
            self.cell.clear_fault(only_recoverable=True)  # a protective stop of an earlier slot is over by now
            task = TrialTask(
                key=booking.job_id,
                stage=stage.name,
                step=stage.step,
                params={**stage.params, CELL_MODELS: paths, **booking.budget},
                seed=study.seeds[0],
                scale=study.scale,
                cpus=self.cpus,
                run_id=run_id,
                tracking_uri=self.tracking_uri,
                runs_root=str(self.runs_root),
            )
            # the trial runner of sweep trials: the same JSON rules, result.json and step timing
            result = run_trial(task, context=lambda t: CellJobContext(t, cell=self.cell, keep_going=keep_going))[
                "result"
            ]
        except Exception as exc:  # noqa: BLE001 - any failure ends the slot interrupted; the job stays resumable
            error = describe_error(exc)
            log.warning("booking %s (job %s) stopped: %s", booking.id, booking.job_id, error)
        finished = error is None and result is not None and result.get("status") == "done"
        done = progress.final(result) if result is not None else dict(progress.mine)
        ended = self.book.end_run(booking.id, finished=finished, progress=done)
        self.current = None
        if run_id is not None:
            self._close_run(run_id, state=ended.state, error=error)
        if error is None and result is not None and result.get("fault"):
            error = json.dumps(result["fault"])
        outcome = JobOutcome(
            booking_id=booking.id,
            job_id=booking.job_id,
            state=ended.state,
            result=result,
            error=error,
            run_id=run_id,
            models=models,
        )
        self.outcomes.append(outcome)
        return outcome

    def _job_run(self, experiment: str, stage: str, booking: Booking) -> tuple[str, dict[str, str]]:
        """Reopen the job's run, or make it at the job's first slot, pinning the booking's models in it; the runs
        this slot judges (name -> run id)."""
        client = self.tracker.client
        exp_id = self.tracker.experiment_id(experiment)
        found = client.search_runs([exp_id], filter_string=f"tags.`{TAG_JOB}` = '{booking.job_id}'", max_results=1)
        params = found[0].data.params if found else {}
        pinned = bool(_prefixed(params, MODEL_RUNS))
        if pinned:  # a later slot: the runs of the job's first, whatever their aliases name now
            models, moved = job_models(client, params, booking.models, artifact=self.model_artifact)
        else:
            models, moved = resolve_models(client, booking.models, artifact=self.model_artifact), {}
        if found:
            run_id = found[0].info.run_id
            client.update_run(run_id, status="RUNNING")
        else:
            tags = {TAG_JOB: booking.job_id, TAG_OWNER: booking.owner, TAG_ROLE: "cell_job", TAG_STAGE: stage}
            run_id = client.create_run(exp_id, tags=tags, run_name=f"{booking.study}-{booking.job_id}").info.run_id
        if not pinned:
            refs = {name: _reference(parse_model_ref(ref)[1]) for name, ref in zip(models, booking.models, strict=True)}
            pin = {MODEL_RUNS: dict(models), MODEL_REFS: refs}
            log_params(client, run_id, {"job_id": booking.job_id, "owner": booking.owner, **pin})
        for name, note in moved.items():
            client.set_tag(run_id, f"{TAG_PINNED}.{name}", f"booking {booking.id}: {note}")
            log.warning("booking %s (job %s) model %s: %s", booking.id, booking.job_id, name, note)
        client.set_tag(run_id, TAG_STATE, "running")
        return run_id, models

    def _close_run(self, run_id: str, *, state: str, error: str | None) -> None:
        client = self.tracker.client
        client.set_tag(run_id, TAG_STATE, state)
        if error:
            client.set_tag(run_id, TAG_ERROR, error[:4000])
        # an interrupted job is reopened (RUNNING) by its next slot
        client.set_terminated(run_id, status="FINISHED" if state == "done" else "KILLED")
