"""A sweep's trials -> the numbers each figure shows: success rates pooled over seeds with 95% Wilson
intervals, and entropies of teacher and student.

Seeds are pooled by counts (successes and attempts summed over the replicates of one setting), which
is the interval of the setting's success rate if every attempt is an independent draw, as the paper
assumes. A figure that has nothing to show gets a ``Missing`` that says what is missing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from ablations.plan import format_value
from ablations.trialrecord import TrialRecord
from rates.intervals import wilson_interval  # the one interval the whole project reports

from dashboards.collect import EVALUATION, GRASP_METRIC, STUDENT, TEACHER, SweepData


@dataclass(frozen=True)
class Missing:
    """Why a figure is not drawn, in words a user can act on."""

    reason: str


@dataclass(frozen=True)
class Estimate:
    """One setting's success rate, pooled over its runs."""

    series: str
    """What the line or bar is (``teacher``, ``student [top_n_weighted=true]``, a model name)."""
    x: Any
    """The swept value (or the setting's label); None for a reference that does not vary with it."""
    rate: float
    low: float
    high: float
    successes: int
    trials: int
    runs: int
    """How many runs (seeds) were pooled."""
    ema: float | None = None
    """Mean over the runs of the paper's EMA of the proxy success rate, where logged."""


@dataclass(frozen=True)
class Spread:
    """A mean over runs with its smallest and largest value (entropies have no binomial interval)."""

    series: str
    x: str
    mean: float
    low: float
    high: float
    runs: int


@dataclass(frozen=True)
class Panel:
    """What one figure shows: its points, and notes on runs left out."""

    points: list[Any]
    notes: list[str] = field(default_factory=list)


def _matches(key: str, name: str) -> bool:
    return key == name or key.endswith(f".{name}")


def setting(labels: Mapping[str, Any], *, drop: Iterable[str] = ()) -> str:
    """A run's labels without its seed, its ``replicate`` (and ``drop``): what its replicates share, as text."""
    dropped = ["seed", "replicate", *drop]
    parts = [f"{k}={format_value(v)}" for k, v in labels.items() if not any(_matches(k, d) for d in dropped)]
    return ", ".join(parts)


def sort_key(value: Any) -> tuple[int, float, str]:
    if isinstance(value, bool) or value is None:
        return (1, 0.0, str(value))
    if isinstance(value, (int, float)):
        return (0, float(value), "")
    return (1, 0.0, str(value))


def pooled(*, series: str, x: Any, counts: list[tuple[int, int]], ema: list[float] | None = None) -> Estimate:
    """``counts``: (successes, attempts) of each run."""
    successes, trials = sum(c[0] for c in counts), sum(c[1] for c in counts)
    low, high = wilson_interval(successes, trials)
    ema_mean = sum(ema) / len(ema) if ema else None
    return Estimate(
        series, x, successes / trials if trials else math.nan, low, high, successes, trials, len(counts), ema_mean
    )


TEACHER_ANGLE = "teacher_angle_"
"""Prefix of a student's proxy metrics at its teacher's angles (the paper's judging protocol)."""
AT_TEACHER_ANGLES = "at the teacher's angles"


def _proxy_counts(trial: TrialRecord, prefix: str = "") -> tuple[int, int] | None:
    m = trial.metrics
    if f"{prefix}proxy_successes" not in m or f"{prefix}n_scenes" not in m:
        return None
    return int(round(m[f"{prefix}proxy_successes"])), int(round(m[f"{prefix}n_scenes"]))


def trainers(data: SweepData) -> list[TrialRecord]:
    return [t for t in data.of_role(TEACHER) + data.of_role(STUDENT) if GRASP_METRIC in t.metrics]


def proxy_success_vs(data: SweepData, param: str) -> Panel | Missing:
    """Proxy success rate of teachers and students against ``param`` (a param of the run or of an
    ancestor); runs that do not depend on ``param`` become a reference (x = None)."""
    runs = trainers(data)
    if not runs:
        stages = ", ".join(data.stages_of(TEACHER) + data.stages_of(STUDENT)) or "teacher/student"
        return Missing(f"no finished runs of stage {stages} with metric {GRASP_METRIC}")
    values = {repr(t.lineage_params[param]) for t in runs if param in t.lineage_params}
    if not values:
        return Missing(f"no teacher or student run has parameter {param}")
    if len(values) < 2:
        return Missing(f"{param} takes one value in this sweep ({values.pop()}): nothing to compare")
    groups: dict[tuple[str, str, str], list[TrialRecord]] = {}
    notes = []
    for t in runs:
        counts = _proxy_counts(t)
        if counts is None:
            notes.append(f"{t.name}: no proxy_successes / n_scenes metrics, left out")
            continue
        x = t.lineage_params.get(param)
        other = setting(t.labels, drop=[param])
        series = t.stage + (f" [{other}]" if other else "")
        groups.setdefault((series, repr(x), ""), []).append(t)
        if _proxy_counts(t, TEACHER_ANGLE) is not None:  # a student judged the paper's way as well
            groups.setdefault(
                (f"{t.stage} {AT_TEACHER_ANGLES}" + (f" [{other}]" if other else ""), repr(x), TEACHER_ANGLE), []
            ).append(t)
    points = []
    for (series, _, prefix), members in groups.items():
        x = members[0].lineage_params.get(param)
        ema = [
            t.metrics[f"{prefix}proxy_success_rate_ema"]
            for t in members
            if f"{prefix}proxy_success_rate_ema" in t.metrics
        ]
        points.append(pooled(series=series, x=x, counts=[_proxy_counts(t, prefix) for t in members], ema=ema))  # type: ignore[misc]
    points.sort(key=lambda p: (not p.series.startswith(TEACHER), p.series, sort_key(p.x)))  # teacher first
    return Panel(points, notes)


def model_names(trial: TrialRecord) -> list[str]:
    """Models an evaluation run judged: ``<name>`` for each ``<name>_success_rate`` + ``<name>_ci_low``."""
    return [
        k[: -len("_success_rate")]
        for k in trial.metrics
        if k.endswith("_success_rate") and f"{k[: -len('_success_rate')]}_ci_low" in trial.metrics
    ]


def simulated_evaluation(data: SweepData) -> Panel | Missing:
    """Success rate of each judged model in the simulated picks, per setting, pooled over seeds."""
    runs = [t for t in data.of_role(EVALUATION) if model_names(t)]
    if not runs:
        return Missing(
            "no finished runs of a simulated evaluation stage (metrics <model>_success_rate and "
            "<model>_ci_low, as evaluate_in_sim logs them)"
        )
    groups: dict[tuple[str, str], list[tuple[int, int]]] = {}
    notes = []
    several = len({t.stage for t in runs}) > 1
    for t in runs:
        label = setting(t.labels)
        x = f"{t.stage}: {label}" if several and label else label or t.stage
        for name in model_names(t):
            # evaluate_in_sim returns the pick counts; the cell's evaluation logs them as metrics
            attempts = t.outputs.get(f"{name}_attempts", t.metrics.get(f"{name}_attempts"))
            if not isinstance(attempts, (int, float)):
                notes.append(f"{t.name}: no {name}_attempts in its result or metrics, left out")
                continue
            n = int(attempts)
            groups.setdefault((name, x), []).append((int(round(t.metrics[f"{name}_success_rate"] * n)), n))
    if not groups:
        return Missing("simulated evaluation runs lack the pick counts (<model>_attempts in result.json)")
    points = [pooled(series=name, x=x, counts=counts) for (name, x), counts in groups.items()]
    return Panel(points, notes)


def _spread(series: str, x: str, values: list[float]) -> Spread:
    return Spread(series, x, sum(values) / len(values), min(values), max(values), len(values))


def entropy_pairs(data: SweepData) -> Panel | Missing:
    """Mean entropy of each student setting's maps next to that of the teachers it learnt from."""
    students = [t for t in data.of_role(STUDENT) if "entropy" in t.metrics]
    if not students:
        stages = ", ".join(data.stages_of(STUDENT)) or "student"
        return Missing(f"no finished runs of stage {stages} with metric entropy")
    by_setting: dict[str, tuple[list[float], dict[str, float]]] = {}
    notes = []
    for s in students:
        student_values, teacher_values = by_setting.setdefault(setting(s.labels) or s.stage, ([], {}))
        student_values.append(s.metrics["entropy"])
        teacher = data.ancestor(s, TEACHER)
        if teacher is not None and "entropy" in teacher.metrics:
            teacher_values[teacher.run_id or teacher.name] = teacher.metrics["entropy"]
        else:
            notes.append(f"{s.name}: its teacher has no entropy metric")
    points: list[Spread] = []
    for x, (student_values, teacher_values) in sorted(by_setting.items()):
        if teacher_values:
            points.append(_spread(TEACHER, x, list(teacher_values.values())))
        points.append(_spread(STUDENT, x, student_values))
    return Panel(points, notes)
