"""Registered models: each model a trial logged is a version of ``<study>-<stage>`` under an alias named by
the trial's grid values, and ``models:/NAME@ALIAS`` names it wherever a run id would (a cell booking's
``--models``, an evaluation stage's ``models``).

The alias rule (``alias_for``), so that a name is guessable from the table of ``ablations runs``: the trial's
grid values along its lineage, in the order of its name, each a short code and its value, joined by ``-``,
then ``s<seed>`` unless the seed is 0. The codes are the step modules' own (``ALIAS_CODES``, e.g.
grasping's ``label_fraction`` f, ``angles_sampled`` k, ``top_n`` n); a parameter without one is its own
name; ``stage.param`` (two stages sweep one name) ``stage_code``. A value is written as in trial names
(0.2, 1, true) with each character an MLflow alias may not hold (only letters, digits, ``_`` and ``-``) as
``_``; a trial without grid values is ``base``. So with grasping's codes ``teacher[label_fraction=0.2,seed=0]``
is ``quickstart-teacher@f0_2`` and ``student[label_fraction=0.1,angles_sampled=16,top_n=2,seed=1]`` is
``...-student@f0_1-k16-n2-s1``. A reference is read by the same rule, so
``models:/label_fraction-student@f0.2`` finds ``@f0_2``.

The driver registers at the end of a sweep every trial it ran or reused that logged a model: a study that
reuses another study's teachers still has its own ``<study>-teacher`` aliases. An alias moves to the newest
run of its trial (a ``--force`` rerun); registering changes no trial key and no run. The model's weights
stay the run's ``model/model.pt`` as well, so resolving an alias gives a run id, and every reader of run
ids (old runs, never registered, included) reads the same file.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from mlflow import MlflowClient
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from rich.markup import escape

from ablations.plan import format_value
from ablations.track import FINISHED, REUSED

MODELS_SCHEME = "models:/"
TAG_MODEL = "ablations.model_uri"
"""Set on a run by ``ctx.log_model``: the logged model's URI (``models:/m-...``), what the driver registers."""
ALIAS_CODES = "ALIAS_CODES"
"""The module-level mapping (parameter name -> short code) by which a step module shortens its parameters
in aliases (``alias_codes``); the platform knows none of its own."""
TAG_REGISTERED = "ablations.registered"
"""Prefix of the tags a trial that read ``models:/NAME@ALIAS`` sets: ``ablations.registered.NAME:ALIAS`` =
``RUN_ID (version N)``, what the alias meant then."""
BASE_ALIAS = "base"
_NOT_ALIAS = re.compile(r"[^\w\-]")
_SEARCH_CHUNK = 100


class UnknownModel(ValueError):
    """A ``models:/NAME@ALIAS`` that names no model version; ``field`` is the request field it came from."""

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class AliasRef:
    """``models:/NAME@ALIAS``, split."""

    name: str
    alias: str

    @property
    def uri(self) -> str:
        return f"{MODELS_SCHEME}{self.name}@{self.alias}"

    @property
    def label(self) -> str:
        """How an evaluation names the model in metrics (MLflow metric names may not hold ``@``)."""
        return f"{self.name}:{self.alias}"


def alias_text(text: str) -> str:
    """``text`` in the characters an MLflow alias may hold (the others as ``_``)."""
    return _NOT_ALIAS.sub("_", text)


def alias_codes(step_paths: Iterable[str]) -> dict[str, str]:
    """The ``ALIAS_CODES`` the modules of ``step_paths`` (``module:function``) declare, merged; ``TypeError``
    for a declaration that is not a mapping of names to non-empty codes, or two modules that give one
    parameter different codes."""
    merged: dict[str, str] = {}
    for module_name in dict.fromkeys(path.partition(":")[0] for path in step_paths):
        declared = getattr(importlib.import_module(module_name), ALIAS_CODES, None)
        if declared is None:
            continue
        if not isinstance(declared, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) and v for k, v in declared.items()
        ):
            raise TypeError(f"{module_name}.{ALIAS_CODES} = {declared!r}: a mapping of parameter name -> short code")
        for param, code in declared.items():
            if merged.setdefault(param, code) != code:
                raise TypeError(
                    f"{module_name}.{ALIAS_CODES}: {param!r} -> {code!r}, another module says {merged[param]!r}"
                )
    return merged


def alias_for(labels: Mapping[str, Any], *, codes: Mapping[str, str] | None = None) -> str:
    """The alias of a trial from its labels (grid values along its lineage, then ``seed``; ``Trial.labels``),
    each parameter shortened by ``codes`` (``alias_codes``; a parameter without one is its own name)."""
    codes = codes or {}
    parts = []
    for name, value in labels.items():
        if name == "seed":
            continue
        stage, _, param = name.rpartition(".")
        code = codes.get(param, param)
        parts.append(alias_text(f"{stage}_{code}" if stage else code) + alias_text(format_value(value)))
    seed = labels.get("seed", 0)
    if seed not in (0, None):
        parts.append(f"s{alias_text(format_value(seed))}")
    return "-".join(parts) or BASE_ALIAS


def registered_name(*, study: str, stage: str) -> str:
    """The registered model of a study's stage (MLflow forbids ``/`` and ``:`` in it)."""
    return re.sub(r"[/:]", "_", f"{study}-{stage}")


def parse_alias_ref(ref: str) -> AliasRef | None:
    """``models:/NAME@ALIAS`` -> its parts (the alias normalised by the rule); None for anything else."""
    if not isinstance(ref, str) or not ref.startswith(MODELS_SCHEME):
        return None
    name, at, alias = ref[len(MODELS_SCHEME) :].rpartition("@")
    if not at or not name or not alias:
        return None
    return AliasRef(name=name, alias=alias_text(alias))


def alias_ref_problem(ref: Any) -> str | None:
    """Why ``ref``, which starts with ``models:/``, is not a ``models:/NAME@ALIAS`` reference; None if it is."""
    if parse_alias_ref(ref) is None:
        return f"{ref!r}: a registered model is named models:/NAME@ALIAS, e.g. models:/label_fraction-student@f0.2"
    return None


def resolve_alias(client: MlflowClient, ref: str, *, field: str) -> ModelVersion:
    """The model version ``models:/NAME@ALIAS`` names (its ``run_id`` the trial's run); ``UnknownModel``
    naming ``field`` and the value otherwise."""
    parsed = parse_alias_ref(ref)
    if parsed is None:
        raise UnknownModel(f"{field}: {alias_ref_problem(ref)}", field=field)
    try:
        version = client.get_model_version_by_alias(parsed.name, parsed.alias)
    except MlflowException:
        raise UnknownModel(f"{field}: {ref!r}: {_missing(client, parsed)}", field=field) from None
    if not version.run_id:
        raise UnknownModel(
            f"{field}: {ref!r}: version {version.version} of {parsed.name!r} comes from no run", field=field
        )
    return version


def logged_model_id(version: ModelVersion) -> str | None:
    """The logged model (``m-...``) behind a version: its ``model_id``, or read from its ``models:/m-...``
    source (a server that does not keep the field)."""
    found = getattr(version, "model_id", None)
    if found:
        return str(found)
    source = str(version.source or "")
    return source[len(MODELS_SCHEME) :] if source.startswith(f"{MODELS_SCHEME}m-") else None


def _missing(client: MlflowClient, ref: AliasRef) -> str:
    """What the tracking server has instead of ``ref``: the model's aliases, or that there is no such model."""
    try:
        model = client.get_registered_model(ref.name)
    except MlflowException:
        return f"no registered model {ref.name!r} on the tracking server"
    aliases = sorted(getattr(model, "aliases", {}) or {})
    return f"registered model {ref.name!r} has no alias {ref.alias!r}; its aliases: {', '.join(aliases) or 'none'}"


@dataclass(frozen=True)
class ModelTrial:
    """A trial of a sweep whose run may hold a logged model."""

    stage: str
    run_id: str
    labels: Mapping[str, Any]


def register_models(
    client: MlflowClient,
    *,
    study: str,
    trials: Iterable[ModelTrial],
    experiment_ids: list[str],
    codes: Mapping[str, str] | None = None,
) -> list[str]:
    """Register every model these trials' runs logged (``TAG_MODEL``) as ``<study>-<stage>@<alias>``; the
    references registered or moved (an alias already on its run is left alone: a resumed sweep re-registers
    nothing)."""
    by_run = {t.run_id: t for t in trials if t.run_id}
    ids = list(by_run)
    logged: dict[str, str] = {}
    for i in range(0, len(ids), _SEARCH_CHUNK):  # one search per hundred runs, not one request per run
        chunk = ids[i : i + _SEARCH_CHUNK]
        quoted = ", ".join(f"'{r}'" for r in chunk)
        for run in client.search_runs(
            experiment_ids, filter_string=f"attributes.run_id IN ({quoted})", max_results=len(chunk)
        ):
            uri = run.data.tags.get(TAG_MODEL)
            if uri:
                logged[run.info.run_id] = uri
    done: list[str] = []
    for run_id, model_uri in logged.items():
        trial = by_run[run_id]
        ref = AliasRef(name=registered_name(study=study, stage=trial.stage), alias=alias_for(trial.labels, codes=codes))
        try:
            if client.get_model_version_by_alias(ref.name, ref.alias).run_id == run_id:
                continue
        except MlflowException:
            pass  # no such model or alias yet
        try:
            client.create_registered_model(
                ref.name,
                description=f"The models of stage {trial.stage!r} of study "
                f"{study!r}, one alias per trial (ablations.registry)",
            )
        except MlflowException as e:
            if e.error_code not in ("RESOURCE_ALREADY_EXISTS", "ALREADY_EXISTS"):
                raise
        model_id = model_uri[len(MODELS_SCHEME) :] if model_uri.startswith(f"{MODELS_SCHEME}m-") else None
        version = client.create_model_version(
            ref.name, source=model_uri, run_id=run_id, model_id=model_id, await_creation_for=0
        )
        client.set_registered_model_alias(ref.name, ref.alias, version.version)
        done.append(ref.uri)
    return done


def register_sweep_models(
    tracker: Any, *, study: str, records: Iterable[Any], console: Any, steps: Iterable[str] = ()
) -> list[str]:
    """At the end of a sweep: register the models of its finished and reused trials (``register_models``,
    aliases shortened by the ``ALIAS_CODES`` of the study's ``steps``), and say how many on ``console``. A
    registry that fails is a warning: the sweep's results stand."""
    trials = [
        ModelTrial(stage=r.stage, run_id=r.run_id, labels=dict(r.labels))
        for r in records
        if r.status in (FINISHED, REUSED) and r.run_id
    ]
    try:
        codes = alias_codes(steps)
        done = register_models(
            tracker.client, study=study, trials=trials, experiment_ids=tracker.experiment_ids(), codes=codes
        )
    except Exception as e:  # noqa: BLE001 - the models stay in their runs; the next sweep registers them
        console.print(f"[yellow]warning:[/] models not registered: {escape(str(e))}")
        return []
    if done:
        console.print(f"registered {len(done)} models, e.g. {done[0]}")
    return done
