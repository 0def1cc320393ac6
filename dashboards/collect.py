"""One sweep as the report reads it: ``ablations.readback``'s trials, each stage's role, the summary tables.

The report never trusts stage names to say what a stage computed: a study may call its teacher stage
``teacher`` or ``imitation``. Roles come from what the runs record: the ``role`` a step declares in its
result (``ablations.stepresult``: ``teacher``, ``student``, ``proxy``, ``pseudo_labels``, ``evaluation``,
``affordance_maps``; any other is ``other``), else the name of the model the run logged (a network is
logged by its role: ``proxy``, ``teacher``, ``student``). Only a stage whose runs do neither (runs logged
before every step declared its role) is read from its records: an ``angles_sampled`` parameter makes a pseudo-labeller,
``<model>_success_rate`` with ``<model>_ci_low`` metrics an evaluation, ``proxy_success_rate`` a teacher
(a student when it reads a pseudo-labeller), ``balanced_accuracy`` in its result a proxy.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ablations.progress import Summary, build_summary
from ablations.readback import read_sweep, sweep_names
from ablations.registry import MODELS_SCHEME, TAG_MODEL
from ablations.stepresult import declared_role
from ablations.track import TAG_SUMMARY, Tracker, TrialRecord
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

TEACHER, STUDENT, PSEUDO, EVALUATION, PROXY, OTHER = (
    "teacher",
    "student",
    "pseudo_labels",
    "evaluation",
    "proxy",
    "other",
)
MAPS = "affordance_maps"
"""The role of a step that logs models' affordance maps as arrays (``affordance_maps/maps.npz``)."""
ROLES = (TEACHER, STUDENT, PSEUDO, EVALUATION, PROXY, MAPS)
GRASP_METRIC = "proxy_success_rate"
PSEUDO_PARAM = "angles_sampled"


class UnknownSweep(LookupError):
    """No sweep of that name on the tracking server; ``available`` lists the names there are."""

    def __init__(self, sweep: str, *, tracking_uri: str, available: list[str]) -> None:
        self.available = available
        names = ", ".join(available) if available else "none"
        super().__init__(f"no sweep named {sweep!r} on {tracking_uri}; sweeps there: {names}")


@dataclass(frozen=True)
class SweepData:
    """The most recently opened parent run of a sweep and its trials."""

    sweep: str
    tracking_uri: str
    parent_run_id: str
    parent_tags: Mapping[str, str]
    trials: tuple[TrialRecord, ...]
    stages: tuple[str, ...]
    """Stages in plan order."""
    roles: Mapping[str, str]
    """Stage -> role (``teacher``, ``student``, ``pseudo_labels``, ``evaluation``, ``proxy``,
    ``affordance_maps``, ``other``)."""
    summary: Summary
    """The comparison tables of ``ablations runs``, one per stage."""
    by_run: Mapping[str, TrialRecord] = field(default_factory=dict)

    def of_role(self, role: str, *, finished: bool = True) -> list[TrialRecord]:
        return [t for t in self.trials if self.roles.get(t.stage) == role and (t.finished or not finished)]

    def stages_of(self, role: str) -> list[str]:
        return [s for s in self.stages if self.roles.get(s) == role]

    def ancestor(
        self, trial: TrialRecord, role: str | None = None, *, where: Callable[[TrialRecord], bool] | None = None
    ) -> TrialRecord | None:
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


def _model_role(client: MlflowClient, trials: list[TrialRecord]) -> str | None:
    """The name of the model a stage's first finished run logged (``ctx.log_model``), if it logged one."""
    uri = next((t.tags[TAG_MODEL] for t in trials if t.finished and t.tags.get(TAG_MODEL)), None)
    if uri is None or not uri.startswith(MODELS_SCHEME):
        return None
    try:
        return client.get_logged_model(uri[len(MODELS_SCHEME) :]).name
    except MlflowException:  # deleted, or a server that keeps no logged models
        return None


def _legacy_role(of_stage: list[TrialRecord], roles: Mapping[str, str]) -> str:
    """What a stage is from its records, for runs whose steps declared no role and logged no model: runs
    logged before every step of grasping declared one (2026-12-21), which a runs dir keeps and a sweep
    reuses. Nothing newer comes here."""
    metric_names = {k for t in of_stage for k in t.metrics}
    if any(PSEUDO_PARAM in t.params for t in of_stage):
        return PSEUDO
    if any(
        k.endswith("_success_rate") and f"{k[: -len('_success_rate')]}_ci_low" in metric_names
        for k in metric_names
        if k != GRASP_METRIC
    ):
        return EVALUATION
    if GRASP_METRIC in metric_names:
        fed_by_pseudo = any(roles.get(s) == PSEUDO for t in of_stage for s in t.upstream_runs)
        return STUDENT if fed_by_pseudo else TEACHER
    if any("balanced_accuracy" in t.outputs for t in of_stage):
        return PROXY
    return OTHER


def _roles(stages: list[str], trials: list[TrialRecord], client: MlflowClient) -> dict[str, str]:
    """Stage -> role: the role its finished runs declare in their results (``other`` for one the report
    does not show apart, or where they disagree), else the name of the model they logged (grasping's steps
    name a network by its role), else ``_legacy_role`` (in plan order, so that a stage's upstream roles
    are known)."""
    roles: dict[str, str] = {}
    for stage in stages:
        of_stage = [t for t in trials if t.stage == stage]
        declared = {declared_role(t.result) for t in of_stage} - {None}
        if declared:
            role = declared.pop() if len(declared) == 1 else OTHER
            roles[stage] = role if role in ROLES else OTHER
            continue
        named = _model_role(client, of_stage)
        roles[stage] = named if named in ROLES else _legacy_role(of_stage, roles)
    return roles


def collect_sweep(*, tracking_uri: str, sweep: str) -> SweepData:
    """Read ``sweep`` back (``ablations.readback``); ``UnknownSweep`` (with the names there are) if it has no
    parent run."""
    tracker = Tracker(tracking_uri)
    found = read_sweep(tracker, sweep)
    if found is None:
        raise UnknownSweep(sweep, tracking_uri=tracking_uri, available=sweep_names(tracker))
    parent, trials = found
    stages = found.stages
    summary_stages = json.loads(parent.data.tags.get(TAG_SUMMARY, "[]"))  # the study's own, maybe none
    return SweepData(
        sweep=sweep,
        tracking_uri=tracking_uri,
        parent_run_id=parent.info.run_id,
        parent_tags=dict(parent.data.tags),
        trials=tuple(trials),
        stages=tuple(stages),
        roles=_roles(stages, trials, tracker.client),
        # Every stage gets a table, the study's summary stages first: the report is the whole record.
        summary=build_summary(list(dict.fromkeys([*(s for s in summary_stages if s in stages), *stages])), trials),
        by_run={t.run_id: t for t in trials if t.run_id},
    )
