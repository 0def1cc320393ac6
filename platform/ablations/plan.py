"""A study -> the DAG of its trials, each keyed by a content hash of what it computes.

A stage's trials are the product of (one trial of each needed stage) x (its own grid) x (the seeds, for
root stages), keeping only lineage-consistent combinations: when two chosen upstream trials share an
ancestor stage they must share the very same ancestor trial, and all upstream trials must carry the
same seed. So ``evaluate`` needing ``[teacher, student]`` gets one trial per (teacher, student of that
teacher), and each seed is one replicate of the whole pipeline. A stage's ``gather`` stages are not
combined: every trial of them with the trial's seed feeds it, under its trial name (one evaluation of
the teachers and students of every grid point).

The key hashes (step path, params, seed, scale, sorted upstream keys): two trials with equal keys
compute the same thing, which is what lets a finished one be reused across sweeps. A scale is a name,
and what it means can change (a preset re-sized): a step module that defines
``scale_fingerprint(scale: str, step: str) -> str`` (``step``: the function's name) has that
fingerprint hashed into the step's trial keys as well, so a changed preset gives new keys and no run of
the old one is reused for it. Such a module may also define ``describe_scale(scale: str, step: str) ->
dict[str, scalar]``, the flat settings the fingerprint hashes: they are logged with the run
(``ablations.runconfig``), never hashed, so they leave the keys as they are.

A plan has at most the study's ``max_trials`` trials: each stage's count (upstream combinations x grid
points) is known before its trials are made, so a grid that would plan a million trials is refused at
once, with the count, instead of filling memory.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import itertools
import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from ablations.spec import SpecError, Stage, Study, study_scale

KEY_HEX = 16


@dataclass(frozen=True)
class Trial:
    """One call of a step: its parameters, seed, scale and the upstream trials it reads."""

    key: str
    """Content hash (hex) of step, params, seed, scale and upstream keys."""
    stage: str
    """Stage name."""
    step: str
    """Import path ``module:function``."""
    params: Mapping[str, Any]
    """Keyword arguments of the step: stage params plus this trial's grid values."""
    seed: int
    """``ctx.seed``: the root seed this trial descends from."""
    scale: str
    """``ctx.scale``."""
    upstream: Mapping[str, str]
    """Input name (the needed stage's, unless the stage's ``needs`` maps it) -> key of the trial that feeds
    it; a gathered trial by its trial name."""
    lineage: Mapping[str, str]
    """Every ancestor stage, and this stage, -> trial key (for lineage consistency)."""
    labels: Mapping[str, Any]
    """What tells this trial apart, for display: grid values along its lineage, then ``seed``."""
    name: str
    """Display name, e.g. ``teacher[label_fraction=0.2,seed=0]``."""

    @property
    def logged_params(self) -> dict[str, Any]:
        """The params as an upstream reader sees them: step params with ``seed`` included."""
        return {**self.params, "seed": self.seed}


def trial_key(
    *,
    step: str,
    params: Mapping[str, Any],
    seed: int,
    scale: str,
    upstream_keys: list[str],
    scale_config: str | None = None,
) -> str:
    """The stable content hash of a trial (short sha256 hex); ``scale_config`` is the step module's
    fingerprint of the scale, when it has one (keys of steps without one do not depend on it)."""
    content: dict[str, Any] = {
        "step": step,
        "params": params,
        "seed": seed,
        "scale": scale,
        "upstream": sorted(upstream_keys),
    }
    if scale_config is not None:
        content["scale_config"] = scale_config
    blob = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:KEY_HEX]


@functools.cache
def step_scale_fingerprint(step: str, scale: str) -> str | None:
    """``scale_fingerprint(scale, function name)`` of the step's module, or None where it has none."""
    module_name, _, function = step.partition(":")
    fingerprint = getattr(importlib.import_module(module_name), "scale_fingerprint", None)
    return None if fingerprint is None else str(fingerprint(scale, function))


@functools.cache
def step_scale_description(step: str, scale: str) -> tuple[tuple[str, Any], ...]:
    """``describe_scale(scale, function name)`` of the step's module as (name, value) pairs (a tuple: the
    cache hands every caller the same object), or () where the module has none."""
    module_name, _, function = step.partition(":")
    describe = getattr(importlib.import_module(module_name), "describe_scale", None)
    return () if describe is None else tuple(dict(describe(scale, function)).items())


def format_value(value: Any) -> str:
    """A compact rendering for names: JSON for containers, plain for scalars."""
    if isinstance(value, str):
        return value
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, dict, bool)) or value is None:
        return json.dumps(value)
    return str(value)


def trial_name(stage: str, labels: Mapping[str, Any]) -> str:
    return f"{stage}[{','.join(f'{k}={format_value(v)}' for k, v in labels.items())}]"


@dataclass(frozen=True)
class Plan:
    """All trials of a study at one scale, in an order where upstreams come first."""

    study: Study
    """The validated study."""
    scale: str
    """Scale every trial runs at."""
    trials: tuple[Trial, ...]
    """Topologically ordered trials."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_key", {t.key: t for t in self.trials})

    def __getitem__(self, key: str) -> Trial:
        return self._by_key[key]  # type: ignore[attr-defined]

    def __iter__(self) -> Iterator[Trial]:
        return iter(self.trials)

    def __len__(self) -> int:
        return len(self.trials)

    def of_stage(self, stage: str) -> list[Trial]:
        return [t for t in self.trials if t.stage == stage]

    def dependants(self, key: str) -> list[Trial]:
        """Trials that (transitively) read the trial ``key``, in plan order."""
        return [t for t in self.trials if t.key != key and key in t.lineage.values()]

    @property
    def spec_hash(self) -> str:
        """Hash of the whole plan (study name and every trial key): equal plans, equal hash."""
        blob = json.dumps({"name": self.study.name, "trials": sorted(t.key for t in self.trials)})
        return hashlib.sha256(blob.encode()).hexdigest()[:KEY_HEX]


def _grid_points(stage: Stage) -> Iterator[dict[str, Any]]:
    names = list(stage.grid)
    return (dict(zip(names, combo)) for combo in itertools.product(*(stage.grid[n] for n in names)))


def _too_many(study: Study, stage: Stage, *, planned: int, combos: int, exact: bool) -> SpecError:
    """The refusal of a plan past ``max_trials``: the count, exact where the stage has no ``exclude``
    (its trials are then combinations x grid points), else a lower bound."""
    points = math.prod(len(v) for v in stage.grid.values())
    if exact:
        count = (
            f"{planned + combos * points} trials ({planned} before this stage and {combos * points} of its "
            f"own: {combos} upstream combinations or seeds x {points} grid points)"
        )
    else:
        count = f"more than {study.max_trials} trials ({planned} before this stage, the rest of its own)"
    return SpecError(
        file=study.path,
        path=f"stages.{stage.name}" + (".grid" if points > 1 else ""),
        message=f"the study would plan {count}; at most max_trials = {study.max_trials} are allowed: shrink the "
        "grid, or raise max_trials in the study file if that many are meant",
    )


def _consistent(chosen: tuple[Trial, ...]) -> tuple[dict[str, str], int] | None:
    """Merged lineage and common seed of a combination of upstream trials, or None if they clash."""
    lineage: dict[str, str] = {}
    seeds = {t.seed for t in chosen}
    if len(seeds) != 1:
        return None
    for t in chosen:
        for stage, key in t.lineage.items():
            if lineage.setdefault(stage, key) != key:
                return None
    return lineage, seeds.pop()


def _labels(study: Study, lineage: Mapping[str, str], points: Mapping[str, Mapping[str, Any]], seed: int) -> dict:
    """Grid values along the lineage (stage order), qualified as ``stage.param`` only where names clash."""
    entries = [(s, k, v) for s in study.topological() if s in lineage for k, v in points.get(s, {}).items()]
    counts: dict[str, int] = {}
    for _, k, _ in entries:
        counts[k] = counts.get(k, 0) + 1
    labels = {(k if counts[k] == 1 and k != "seed" else f"{s}.{k}"): v for s, k, v in entries}
    labels["seed"] = seed
    return labels


def _excluded(stage: Stage, points: Mapping[str, Mapping[str, Any]], seed: int) -> bool:
    """Whether one of the stage's ``exclude`` items matches this trial (by bare grid parameter names)."""
    values: dict[str, Any] = {k: v for point in points.values() for k, v in point.items()}
    values["seed"] = seed
    return any(all(k in values and values[k] == v for k, v in entry.items()) for entry in stage.exclude)


def build_plan(study: Study, *, scale: str | None = None) -> Plan:
    """Expand ``study`` into its trials at ``scale`` (default: the study's own)."""
    scale = study_scale(study, scale)
    by_stage: dict[str, list[Trial]] = {}
    # Grid values of each trial by stage, so that descendants can show what they descend from.
    points_of: dict[str, dict[str, Any]] = {}
    trials: list[Trial] = []
    for stage_name in study.topological():
        stage = study.stages[stage_name]
        combos: list[tuple[tuple[Trial, ...], dict[str, str], int]] = []
        points = math.prod(len(v) for v in stage.grid.values())
        budget = study.max_trials - len(trials)
        if stage.needs:
            for tried, chosen in enumerate(itertools.product(*(by_stage[n] for n in stage.needs))):
                merged = _consistent(chosen)
                if merged is not None:
                    combos.append((chosen, *merged))
                    # Counted to the end for the exact count, unless the product of the upstreams is huge.
                    if tried > 100 * study.max_trials and not stage.exclude and len(combos) * points > budget:
                        raise _too_many(study, stage, planned=len(trials), combos=len(combos), exact=False)
        else:
            combos = [((), {}, seed) for seed in study.seeds]
        if len(combos) * points > budget and not stage.exclude:
            raise _too_many(study, stage, planned=len(trials), combos=len(combos), exact=True)
        made: list[Trial] = []
        for chosen, lineage, seed in combos:
            # gathered: every trial of those stages with this seed, named by its trial name
            gathered = {t.name: t.key for g in stage.gather for t in by_stage[g] if t.seed == seed}
            for point in _grid_points(stage):
                params = {**stage.params, **point}
                upstream = {**{stage.input_name(t.stage): t.key for t in chosen}, **gathered}
                key = trial_key(
                    step=stage.step,
                    params=params,
                    seed=seed,
                    scale=scale,
                    upstream_keys=list(upstream.values()),
                    scale_config=step_scale_fingerprint(stage.step, scale),
                )
                if key in points_of:
                    # Same step, params, seed and inputs as another trial: the two would share one run.
                    other = next(t.name for t in [*trials, *made] if t.key == key)
                    raise SpecError(
                        file=study.path,
                        path=f"stages.{stage_name}",
                        message=f"its trial with {point or 'no grid values'} computes exactly what {other} "
                        "computes (same step, params, seed and inputs); make their params differ",
                    )
                full_lineage = {**lineage, **gathered, stage_name: key}
                by_stage_points = {s: points_of[k] for s, k in lineage.items()} | {stage_name: point}
                if _excluded(stage, by_stage_points, seed):
                    continue
                if len(made) >= budget:  # only with exclude: its trials are counted as they are made
                    raise _too_many(study, stage, planned=len(trials), combos=len(combos), exact=False)
                labels = _labels(study, full_lineage, by_stage_points, seed)
                points_of[key] = point
                made.append(
                    Trial(
                        key=key,
                        stage=stage_name,
                        step=stage.step,
                        params=params,
                        seed=seed,
                        scale=scale,
                        upstream=upstream,
                        lineage=full_lineage,
                        labels=labels,
                        name=trial_name(stage_name, labels),
                    )
                )
        by_stage[stage_name] = made
        trials.extend(made)
    return Plan(study=study, scale=scale, trials=tuple(trials))
