"""One sweep read back from MLflow: its trials with params, final metrics, results and lineage.

The report never trusts stage names to say what a stage computed: a study may call its teacher stage
``teacher`` or ``imitation``. Roles come from what the runs logged: the ``role`` a step declares in its
result (``teacher``, ``student``, ``affordance_maps``, ...) where it says one, else from the metrics the
step functions of ``grasping.studies`` log: a stage whose runs log ``proxy_success_rate`` trains a grasp network, and
is a *student* when it reads a stage with an ``angles_sampled`` parameter (the pseudo-labeller), else a
*teacher*; a stage whose runs log ``<model>_success_rate`` with ``<model>_ci_low`` is a simulated
*evaluation*; a stage with ``balanced_accuracy`` results is the affordance *proxy*.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from ablations.progress import Summary, build_summary
from ablations.track import (
    FAILED,
    FINISHED,
    PENDING,
    REUSED,
    RUNNING,
    SKIPPED,
    TAG_ROLE,
    TAG_SUMMARY,
    TAG_SWEEP,
    TAG_UPSTREAM_RUNS,
    TrialRecord,
    Tracker,
)
from mlflow.entities import Run, ViewType

TEACHER, STUDENT, PSEUDO, EVALUATION, PROXY, OTHER = "teacher", "student", "pseudo_labels", "evaluation", "proxy", "other"
MAPS = "affordance_maps"
"""The role of a step that logs models' affordance maps as arrays (``affordance_maps/maps.npz``)."""
GRASP_METRIC = "proxy_success_rate"
PSEUDO_PARAM = "angles_sampled"


class UnknownSweep(LookupError):
    """No sweep of that name on the tracking server; ``available`` lists the names there are."""

    def __init__(self, sweep: str, *, tracking_uri: str, available: list[str]) -> None:
        self.available = available
        names = ", ".join(available) if available else "none"
        super().__init__(f"no sweep named {sweep!r} on {tracking_uri}; sweeps there: {names}")


@dataclass(frozen=True)
class TrialRun:
    """A trial of the sweep as the report needs it."""

    stage: str
    name: str
    run_id: str | None
    status: str
    labels: Mapping[str, Any]
    """Grid values along its lineage and ``seed`` (what tells it apart in the sweep)."""
    params: Mapping[str, Any]
    """Its own params, JSON-decoded where they parse."""
    lineage_params: Mapping[str, Any]
    """Its params, then those of every ancestor trial it does not set itself (nearest ancestor first)."""
    metrics: Mapping[str, float]
    """Latest value of each metric (the last epoch, for per-epoch histories)."""
    result: Mapping[str, Any]
    """The step's returned dict (``result.json``); empty unless finished."""
    upstream_runs: Mapping[str, str]
    """Needed stage -> run id of the trial that fed this one."""

    @property
    def finished(self) -> bool:
        return self.status in (FINISHED, REUSED)

    @property
    def seed(self) -> Any:
        return self.labels.get("seed", self.params.get("seed"))


@dataclass(frozen=True)
class SweepData:
    """The most recently opened parent run of a sweep and its trials."""

    sweep: str
    tracking_uri: str
    parent_run_id: str
    parent_tags: Mapping[str, str]
    trials: tuple[TrialRun, ...]
    stages: tuple[str, ...]
    """Stages in plan order."""
    roles: Mapping[str, str]
    """Stage -> role (``teacher``, ``student``, ``pseudo_labels``, ``evaluation``, ``proxy``,
    ``affordance_maps``, ``other``)."""
    summary: Summary
    """The comparison tables of ``ablations runs``, one per stage."""
    by_run: Mapping[str, TrialRun] = field(default_factory=dict)

    def of_role(self, role: str, *, finished: bool = True) -> list[TrialRun]:
        return [t for t in self.trials if self.roles.get(t.stage) == role and (t.finished or not finished)]

    def stages_of(self, role: str) -> list[str]:
        return [s for s in self.stages if self.roles.get(s) == role]

    def ancestor(self, trial: TrialRun, role: str | None = None, *,
                 where: Callable[[TrialRun], bool] | None = None) -> TrialRun | None:  # fmt: skip
        """The nearest upstream trial (breadth first) of ``role`` and for which ``where`` holds, or None."""
        pending, seen = [trial], set()
        while pending:
            current = pending.pop(0)
            for run_id in current.upstream_runs.values():
                up = self.by_run.get(run_id)
                if up is None or run_id in seen:
                    continue
                seen.add(run_id)
                if (role is None or self.roles.get(up.stage) == role) and (where is None or where(up)):
                    return up
                pending.append(up)
        return None


def _decode(value: str) -> Any:
    try:
        return json.loads(value)
    except (TypeError, ValueError):
        return value


def sweep_names(tracker: Tracker) -> list[str]:
    """Names of every sweep with a parent run on the server, sorted."""
    ids = [e.experiment_id for e in tracker.client.search_experiments(view_type=ViewType.ACTIVE_ONLY)]
    if not ids:
        return []
    runs = tracker.client.search_runs(ids, filter_string=f"tags.`{TAG_ROLE}` = 'sweep'", max_results=5000)
    return sorted({r.data.tags[TAG_SWEEP] for r in runs if TAG_SWEEP in r.data.tags})


def _roles(stages: list[str], runs: dict[str, list[Run]], params: dict[str, list[Mapping[str, Any]]],
           results: dict[str, list[Mapping[str, Any]]]) -> dict[str, str]:
    roles: dict[str, str] = {}
    declared_roles = (TEACHER, STUDENT, PSEUDO, EVALUATION, PROXY, MAPS)
    for stage in stages:
        metric_names = {k for r in runs[stage] for k in r.data.metrics}
        declared = {r.get("role") for r in results[stage]} - {None}
        if len(declared) == 1 and next(iter(declared)) in declared_roles:  # the step said what it is
            roles[stage] = str(declared.pop())
        elif any(PSEUDO_PARAM in p for p in params[stage]):
            roles[stage] = PSEUDO
        elif any(k.endswith("_success_rate") and f"{k[: -len('_success_rate')]}_ci_low" in metric_names
                 for k in metric_names if k != GRASP_METRIC):  # fmt: skip
            roles[stage] = EVALUATION
        elif GRASP_METRIC in metric_names:
            roles[stage] = TEACHER  # a student is told apart below, once every stage has a role
        elif any("balanced_accuracy" in r for r in results[stage]):
            roles[stage] = PROXY
        else:
            roles[stage] = OTHER
    for stage in stages:
        if roles[stage] != TEACHER or any(r.get("role") == TEACHER for r in results[stage]):
            continue
        upstream = {s for r in runs[stage] for s in json.loads(r.data.tags.get(TAG_UPSTREAM_RUNS, "{}"))}
        if any(roles.get(s) == PSEUDO for s in upstream):
            roles[stage] = STUDENT
    return roles


def _status(run: Run | None) -> str:
    if run is None:
        return PENDING
    return {"FINISHED": FINISHED, "FAILED": FAILED, "RUNNING": RUNNING}.get(run.info.status, SKIPPED)


def _read(tracker: Tracker, sweep: str) -> tuple[Run, list[TrialRecord], dict[str, Run]]:
    """The newest parent run, its trials and their runs, in a few calls: ``Tracker.read_sweep`` asks
    for each run and result one by one, which takes seconds per hundred trials; here the children come
    in one search and the results are fetched in parallel."""
    exp_id = tracker.experiment_id(sweep, create=False)
    parents = tracker.parents(sweep, exp_id) if exp_id is not None else []
    if not parents:
        raise UnknownSweep(sweep, tracking_uri=tracker.uri, available=sweep_names(tracker))
    parent = parents[0]
    children = tracker.children(parent, exp_id)
    runs = {r.info.run_id: r for r in children}
    listed = tracker.listed_trials(parent, children)
    records = [TrialRecord(key=i["key"], stage=i["stage"], name=i["name"], labels=i["labels"], run_id=i.get("run_id"))
               for i in listed]  # fmt: skip
    with ThreadPoolExecutor(max_workers=8) as pool:
        # Reused trials may live in other sweeps' experiments: fetched by id.
        elsewhere = [r.run_id for r in records if r.run_id and r.run_id not in runs]
        runs.update({run.info.run_id: run for run in pool.map(tracker.client.get_run, elsewhere)})
        for rec in records:
            rec.status = _status(runs.get(rec.run_id or ""))
        done = [rec for rec in records if rec.status == FINISHED]
        for rec, result in zip(done, pool.map(lambda r: tracker.read_result(r.run_id or ""), done)):
            rec.result = result
    return parent, records, runs


def collect_sweep(*, tracking_uri: str, sweep: str) -> SweepData:
    """Read ``sweep`` back; ``UnknownSweep`` (with the names there are) if it has no parent run."""
    tracker = Tracker(tracking_uri)
    parent, records, runs = _read(tracker, sweep)
    stages = list(dict.fromkeys(r.stage for r in records))
    own = {rid: {k: _decode(v) for k, v in run.data.params.items()} for rid, run in runs.items()}
    ups = {rid: json.loads(run.data.tags.get(TAG_UPSTREAM_RUNS, "{}")) for rid, run in runs.items()}

    def lineage(rid: str) -> dict[str, Any]:
        merged: dict[str, Any] = {}
        pending, seen = [rid], set()
        while pending:
            current = pending.pop(0)
            if current in seen or current not in own:
                continue
            seen.add(current)
            for k, v in own[current].items():
                merged.setdefault(k, v)
            pending.extend(ups[current].values())
        return merged

    trials = []
    for rec in records:
        run = runs.get(rec.run_id or "")
        trials.append(
            TrialRun(
                stage=rec.stage, name=rec.name, run_id=rec.run_id, status=rec.status, labels=dict(rec.labels),
                params=own.get(rec.run_id or "", {}), lineage_params=lineage(rec.run_id) if rec.run_id else {},
                metrics=dict(run.data.metrics) if run else {}, result=dict(rec.result or {}),
                upstream_runs=ups.get(rec.run_id or "", {}),
            )
        )  # fmt: skip
    by_stage_runs = {s: [runs[t.run_id] for t in trials if t.stage == s and t.run_id in runs] for s in stages}
    by_stage_params = {s: [t.params for t in trials if t.stage == s] for s in stages}
    by_stage_results = {s: [t.result for t in trials if t.stage == s] for s in stages}
    summary_stages = json.loads(parent.data.tags.get(TAG_SUMMARY, "[]"))
    return SweepData(
        sweep=sweep, tracking_uri=tracking_uri, parent_run_id=parent.info.run_id, parent_tags=dict(parent.data.tags),
        trials=tuple(trials), stages=tuple(stages),
        roles=_roles(stages, by_stage_runs, by_stage_params, by_stage_results),
        # Every stage gets a table, the study's summary stages first: the report is the whole record.
        summary=build_summary(list(dict.fromkeys([*(s for s in summary_stages if s in stages), *stages])), records),
        by_run={t.run_id: t for t in trials if t.run_id},
    )  # fmt: skip
