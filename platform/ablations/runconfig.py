"""The whole configuration of a trial, as its run's MLflow params.

A run logs what it computed with, so that MLflow's compare, group-by and parallel coordinates see every
run of a study on the same axes: its step's params and ``seed``, the grid values it inherits from its
upstream trials (a student descends from a teacher's ``label_fraction``), and the settings of its scale
that its step reads, under ``scale.`` (``describe_scale`` of the step's module; see ``ablations.plan``).

None of this is hashed: a trial's key comes from the plan, never from what its run logs, so adding
params here leaves every key, and so every reuse, as it was. What a downstream step reads as
``ctx.upstream(stage).params`` stays the step's own params (``Trial.logged_params``).

MLflow caps a param's key at 250 characters and its value at 6000: a longer value is cut with ``…``
(``track.flatten``); a longer key keeps its start and ends in a hash of the whole, so two long keys never
become one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

from ablations.plan import Trial, step_scale_description
from ablations.spec import Study
from ablations.track import flatten

SCALE_PREFIX = "scale."
"""Prefix of the scale's settings among a run's params, e.g. ``scale.student_train.lr``."""
KEY_MAX = 250
"""MLflow's limit on a param key (``MAX_ENTITY_KEY_LENGTH``)."""
_KEY_HASH = 12


def bounded_key(key: str) -> str:
    """``key`` within MLflow's limit: a longer one keeps its first characters and a hash of the whole."""
    if len(key) <= KEY_MAX:
        return key
    digest = hashlib.sha256(key.encode()).hexdigest()[:_KEY_HASH]
    return f"{key[: KEY_MAX - _KEY_HASH - 1]}-{digest}"  # "-": among the few characters MLflow allows in a key


def _put(config: dict[str, Any], key: str, value: Any, *, qualified: str) -> None:
    """Add ``key``, or ``qualified`` where ``key`` is taken by another value: MLflow refuses a param
    logged twice with two values, and a run's own value must never be hidden by an inherited one."""
    if key not in config:
        config[key] = value
    elif config[key] != value and qualified not in config:
        config[qualified] = value


def _grid_stage(trial: Trial, study: Study, name: str) -> str:
    """The stage of the trial's lineage whose grid sweeps ``name`` (its own stage if none does)."""
    for stage in study.topological():
        if stage in trial.lineage and name in study.stages[stage].grid:
            return stage
    return trial.stage


def run_config(trial: Trial, *, study: Study) -> dict[str, Any]:
    """The trial's own params and seed, then its inherited grid values, then ``scale.*`` settings."""
    config: dict[str, Any] = dict(trial.logged_params)
    for name, value in trial.labels.items():
        # A label is bare (``label_fraction``), or ``stage.param`` where two stages sweep one name.
        qualified = name if "." in name else f"{_grid_stage(trial, study, name)}.{name}"
        _put(config, name, value, qualified=qualified)
    for name, value in step_scale_description(trial.step, trial.scale):
        _put(config, f"{SCALE_PREFIX}{name}", value, qualified=f"{SCALE_PREFIX}{trial.stage}.{name}")
    return config


def mlflow_params(config: Mapping[str, Any]) -> dict[str, str]:
    """``config`` as MLflow params: flat dotted keys within 250 characters, string values within 6000."""
    return {bounded_key(k): v for k, v in flatten(config).items()}


def trial_params(trial: Trial, *, study: Study) -> dict[str, str]:
    """What the run of ``trial`` logs as its params."""
    return mlflow_params(run_config(trial, study=study))
