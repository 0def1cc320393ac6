"""What a study file may ask of ``evaluate_in_sim``, checked when it loads, and how an evaluation names its models.

``check_stage`` (the platform calls it for every stage of ``grasping.studies``, which re-exports it) finds
what ``evaluate_in_sim`` would refuse beyond its signature: combinations of its parameters, models of
upstream stages that hold none, ``pairs`` that name no model of the evaluation, a bank mode without a
bank stage. The names it checks ``pairs`` against are made here too, for the step to use
(``model_label``, ``registered_label``), so the rule and its check never drift apart.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import Any

from grasping.sim_eval import PROXY_PROTOCOLS, PROXY_STATISTICS, evaluation_problem

MODEL_STEPS = ("train_teacher", "train_student", "train_student_online", "train_affordance", "refit_affordance")
"""Steps whose runs hold a model (``model/model.pt``): what an evaluation may name in ``models``."""
REGISTERED_PREFIX = "models:/"
"""An evaluation's ``models`` entry that names a registered model, ``models:/NAME@ALIAS`` (resolved when the
trial runs: ``ctx.registered_model``), rather than a stage."""
_NOT_ALIAS = re.compile(r"[^\w\-]")


def registered_label(model: str) -> str:
    """How an evaluation names ``models:/NAME@ALIAS`` in its metrics and ``pairs``: ``NAME:ALIAS``, the alias
    in the characters MLflow allows it (``.`` as ``_``: ``label_fraction-student:f0_2``)."""
    name, _, alias = model[len(REGISTERED_PREFIX) :].rpartition("@")
    return f"{name}:{_NOT_ALIAS.sub('_', alias)}"


def model_label(stage: str, trial_name: str) -> str:
    """A gathered trial's model name, usable in metric names: ``teacher[label_fraction=0.1,seed=0]`` ->
    ``teacher:label_fraction:0.1`` (the seed is the evaluation's own)."""
    inside = trial_name[len(stage) + 1 : -1] if trial_name.startswith(f"{stage}[") else ""
    parts = [p.replace("=", ":") for p in inside.split(",") if p and not p.startswith("seed=")]
    return re.sub(r"[^\w.\-: /]", "_", ":".join([stage, *parts]))


def _registered_problem(model: str) -> str | None:
    """Why a ``models:/`` entry is not ``models:/NAME@ALIAS``, or None."""
    name, at, alias = model[len(REGISTERED_PREFIX) :].rpartition("@")
    if at and name and alias:
        return None
    return f"{model!r}: a registered model is named models:/NAME@ALIAS, e.g. models:/label_fraction-student@f0.2"


def _values(params: Mapping[str, Any], grid: Mapping[str, list], name: str, default: Any) -> list[tuple[str, Any]]:
    """Every value a stage gives ``name``, with the field that gives it."""
    if name in grid:
        return [(f"grid.{name}.{i}", v) for i, v in enumerate(grid[name])]
    return [(f"params.{name}", params[name]) if name in params else (f"params.{name}", default)]


def _label_value(value: Any) -> str:
    """A grid value as trial names (and so gathered model names) write it (``ablations.plan.format_value``)."""
    if isinstance(value, bool) or value is None or isinstance(value, (list, dict)):
        return json.dumps(value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _pair_problem(
    name: Any, *, models: list[str], gather: tuple[str, ...], grids: Mapping[str, Mapping[str, list]]
) -> str | None:
    """Why ``name`` is not a model of this evaluation (a needed model stage, or ``stage:param:value...`` of a
    gathered one with values of its grid), or None."""
    if not isinstance(name, str):
        return f"{name!r} is not a model name"
    if name in {registered_label(m) for m in models if m.startswith(REGISTERED_PREFIX)}:
        return None
    stage, *rest = name.split(":")
    if stage not in models:
        return f"{name!r}: {stage!r} is not one of the models {models}"
    if stage not in gather:
        return None if not rest else f"{name!r}: {stage!r} is a needed stage (one model): write {stage!r}"
    if len(rest) % 2 or not rest:
        return f"{name!r}: a gathered model is named stage:param:value, e.g. {stage}:label_fraction:0.1"
    grid = grids.get(stage, {})
    for param, value in zip(rest[::2], rest[1::2]):
        allowed = [_label_value(v) for v in grid.get(param, [])]
        if param not in grid:
            return f"{name!r}: {stage!r} has no grid parameter {param!r}; it has {', '.join(grid) or 'none'}"
        if value not in allowed:
            return f"{name!r}: {param}={value} is not in the grid of {stage!r}; allowed: {', '.join(allowed)}"
    return None


def check_stage(
    *,
    step: str,
    params: Mapping[str, Any],
    grid: Mapping[str, list],
    needs: Mapping[str, str],
    cpus: float,
    gather: tuple[str, ...] = (),
    grids: Mapping[str, Mapping[str, list]] | None = None,
) -> tuple[str, str] | None:
    """What ``evaluate_in_sim`` would refuse beyond its signature (combinations of its parameters, the
    models its upstream stages hold), found when the study file loads (the platform calls this for every
    stage whose step is in ``grasping.studies``, which re-exports it): the field and what is allowed, or None."""
    if step != "evaluate_in_sim":  # bank_states' parameters carry their constraints in its signature
        return None
    for mode_at, mode in _values(params, grid, "mode", "episodes"):
        for picks_at, picks in _values(params, grid, "picks", None):
            for models_at, models in _values(params, grid, "models", ["teacher", "student"]):
                for rec_at, record in _values(params, grid, "record_episodes", 1):
                    for inf_at, inference in _values(params, grid, "inference", "local"):
                        problem = evaluation_problem(
                            mode=mode,
                            picks=picks,
                            models=models,
                            record_episodes=record,
                            inference=inference,
                            proxy_protocols=params.get("proxy_protocols", list(PROXY_PROTOCOLS)),
                            proxy_statistics=params.get("proxy_statistics", list(PROXY_STATISTICS)),
                        )
                        if problem:
                            at = {
                                "mode": mode_at,
                                "picks": picks_at,
                                "models": models_at,
                                "record_episodes": rec_at,
                                "inference": inf_at,
                            }.get(problem[0], f"params.{problem[0]}")
                            return at, problem[1]
                for i, model in enumerate(models):
                    if isinstance(model, str) and model.startswith(REGISTERED_PREFIX):
                        problem = _registered_problem(model)
                        if problem:
                            return f"{models_at}.{i}", problem
                        continue
                    if model not in needs:
                        return f"{models_at}.{i}", (
                            f"model {model!r} is not a stage this one needs; needs: {', '.join(needs) or 'none'}"
                        )
                    if needs[model].rpartition(":")[2] not in MODEL_STEPS:
                        return f"{models_at}.{i}", (
                            f"stage {model!r} runs {needs[model]}, which holds no model; "
                            f"a model comes from {', '.join(MODEL_STEPS)}"
                        )
                for pairs_at, listed in _values(params, grid, "pairs", None):
                    if listed is None:
                        continue
                    if not isinstance(listed, list) or not all(isinstance(p, list) and len(p) == 2 for p in listed):
                        return pairs_at, f"{listed!r}: must be a list of [first, second] model names"
                    for i, pair in enumerate(listed):
                        for j, name in enumerate(pair):
                            problem = _pair_problem(name, models=list(models), gather=tuple(gather), grids=grids or {})
                            if problem:
                                return f"{pairs_at}.{i}.{j}", problem
            if mode == "bank":
                for bank_at, bank in _values(params, grid, "bank", "bank"):
                    if bank not in needs or needs[bank].rpartition(":")[2] != "bank_states":
                        return bank_at, (
                            f"bank mode reads the bank of stage {bank!r}, which must be a needed "
                            f"stage running grasping.studies:bank_states"
                        )
    for where, proxy in _values(params, grid, "score_with_proxy", False):
        if proxy and "proxy" not in needs:
            return where, "score_with_proxy needs the proxy stage in needs"
    return None
