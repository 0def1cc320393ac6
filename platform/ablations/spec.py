"""Study YAML -> a validated, frozen ``Study``; every mistake is one line naming file, line and field.

Validation happens entirely at load time, before anything is started: the YAML is read within bounds
(``ablations.studyfile``: size, nesting, alias expansion, UTF-8), the structure by pydantic models, and
each stage's step against its signature (``ablations.stepsig``: the module a study may name, ``ctx``
first, parameter names, required ones, and every value against its type hint and the constraints the
hint carries); the scales are the step modules' (``ablations.scales``). Line numbers come from the
composed YAML node tree, so errors point into the file. Checks across stages are ``ablations.stagegraph``'s;
the validated records are ``ablations.study``'s (re-exported here, where the rest of the platform imports
them from).
"""

from __future__ import annotations

import builtins
import importlib
import json
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ablations.inputs import check_inputs, input_entries
from ablations.scales import check_scale, common_scales
from ablations.stagegraph import check_exclude, check_with_step_module, find_cycle
from ablations.stepsig import RESERVED_PARAMS, check_step, import_step
from ablations.study import DEFAULT_MAX_TRIALS, DEFAULT_RETRIES, Resources, SpecError, Stage, Study
from ablations.studyfile import Locator, StudyFileError, find_duplicate_key, format_loc, parse_yaml, read_text

_STAGE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")
_MODULE_NAME = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
Loc = tuple[str | int, ...]

__all__ = [  # with what other modules import from here: the records, the error, the step importer
    "DEFAULT_MAX_TRIALS",
    "DEFAULT_RETRIES",
    "Resources",
    "SpecError",
    "Stage",
    "Study",
    "import_step",
    "load_study",
    "resolve_exception",
    "study_scale",
]


# ----------------------------------------------------------------------------- raw structure (pydantic)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class _ResourcesModel(_Strict):
    cpus: float = Field(1.0, gt=0, description="CPUs reserved per trial (Ray num_cpus).")
    gpus: float = Field(0.0, ge=0, description="GPUs reserved per trial (Ray num_gpus).")
    custom: dict[str, float] = Field(default_factory=dict, description="Custom Ray resources, e.g. robot_cell: 1.")
    actors: int | Literal["auto"] = Field(
        0,
        description="Pool actors of a trial's ctx.map, 1 CPU each anywhere on the cluster ('auto': one per "
        "CPU of the cluster); 0: the pool shares the trial's own CPUs.",
    )

    @field_validator("actors")
    @classmethod
    def _actors_non_negative(cls, v: int | str) -> int | str:
        if isinstance(v, int) and v < 0:
            raise ValueError("must be an integer >= 0 or 'auto'")
        return v


class _StageModel(_Strict):
    step: str = Field(description="Import path 'module:function' of the step.")
    needs: list[str] | dict[str, str] = Field(
        default_factory=list, description="Upstream stages, each read by its own name, or {input: stage}."
    )
    gather: list[str] = Field(
        default_factory=list, description="Upstream stages every trial of which (same seed) feeds each trial."
    )
    params: dict[str, Any] = Field(default_factory=dict, description="Fixed keyword parameters.")
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="Lists whose product gives the trials.")
    resources: _ResourcesModel = Field(default_factory=_ResourcesModel)
    retries: int = Field(DEFAULT_RETRIES, ge=0, description="Retries of a trial whose worker or node was lost.")
    retry_exceptions: list[str] = Field(
        default_factory=list, description="Exception class names the step raises that are retried too."
    )
    max_concurrent: int | None = Field(None, ge=1, description="At most this many trials of the stage at once.")
    exclude: list[dict[str, Any]] = Field(
        default_factory=list, description="Combinations left out: grid values (own or upstream) or seed."
    )


class _StudyModel(_Strict):
    name: str = Field(min_length=1, description="Sweep name; also the MLflow experiment name.")
    description: str = ""
    scale: str | None = Field(None, min_length=1, description="Default scale; its step modules' first if unset.")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    stages: dict[str, _StageModel] = Field(min_length=1)
    summary: list[str] | None = None
    step_modules: list[str] = Field(
        default_factory=list, description="Modules (or packages) outside the project that steps may come from."
    )
    max_trials: int = Field(DEFAULT_MAX_TRIALS, ge=1, description="The most trials the study may plan.")


def _model_at(loc: Loc) -> type[BaseModel] | None:
    """The model that owns the mapping at ``loc`` (for listing allowed keys)."""
    if loc == ():
        return _StudyModel
    if len(loc) == 2 and loc[0] == "stages":
        return _StageModel
    if len(loc) == 3 and loc[0] == "stages" and loc[2] == "resources":
        return _ResourcesModel
    return None


# ----------------------------------------------------------------------------- helpers


def _pydantic_message(err: Mapping[str, Any], loc: Loc) -> str:
    kind = err["type"]
    if kind == "extra_forbidden":
        model = _model_at(loc[:-1])
        allowed = ", ".join(model.model_fields) if model else "none"
        return f"unknown key {loc[-1]!r}; allowed keys: {allowed}"
    if kind == "missing":
        return "required field is missing"
    return f"{err.get('input')!r}: {err['msg']}"


def resolve_exception(name: str) -> type[BaseException]:
    """A builtin exception name (``ValueError``) or ``module.Class`` / ``module:Class``."""
    if ":" in name or "." in name:
        module_name, _, attr = name.replace(":", ".").rpartition(".")
        obj = getattr(importlib.import_module(module_name), attr, None)
    else:
        obj = getattr(builtins, name, None)
    if not (isinstance(obj, type) and issubclass(obj, BaseException)):
        raise ValueError(f"{name!r} is not an exception class")
    return obj


# ----------------------------------------------------------------------------- loading


def load_study(path: Path | str) -> Study:
    """Read and validate a study file; raises ``SpecError`` on the first problem found."""
    path = Path(path)
    try:
        root, data = parse_yaml(read_text(path))
    except OSError as e:
        raise SpecError(file=path, path="", message=f"cannot read study file ({e.strerror})") from None
    except StudyFileError as e:
        raise SpecError(file=path, path="", line=e.line, message=e.message) from None
    where = Locator(root)

    def fail(loc: Loc, message: str, *, key: bool = False) -> SpecError:
        return SpecError(file=path, path=format_loc(loc), line=where.line(loc, key=key), message=message)

    if not isinstance(data, dict):
        raise fail((), "a study file is a mapping with at least 'name' and 'stages'")
    dup = find_duplicate_key(root)
    if dup:
        raise SpecError(file=path, path=format_loc(dup[0]), line=dup[1], message="duplicate key")
    try:
        json.dumps(data)
    except (TypeError, ValueError) as e:
        raise fail((), f"values must be plain YAML (numbers, strings, lists, mappings): {e}") from None

    try:
        raw = _StudyModel.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        loc = tuple(err["loc"])
        # A value typed as a dict/list reports the container; missing fields point at the owner.
        if err["type"] == "missing":
            raise fail(loc, f"required field {loc[-1]!r} is missing") from None
        raise fail(loc, _pydantic_message(err, loc), key=err["type"] == "extra_forbidden") from None

    for i, module in enumerate(raw.step_modules):
        if not _MODULE_NAME.match(module):
            raise fail(("step_modules", i), f"{module!r} is not a module name; write e.g. 'mylab.steps'")
    stages: dict[str, Stage] = {}
    for name, st in raw.stages.items():
        sloc: Loc = ("stages", name)
        if not _STAGE_NAME.match(name):
            raise fail(sloc, f"stage name {name!r} must be letters, digits, '_' or '-'", key=True)
        needs = input_entries(st.needs, (*sloc, "needs"))
        for section, entries in (("needs", needs), ("gather", input_entries(st.gather, (*sloc, "gather")))):
            for at, _, need in entries:
                if need not in raw.stages:
                    raise fail(at, f"unknown stage {need!r}; stages are: {', '.join(raw.stages)}")
                if need == name:
                    raise fail(at, "a stage cannot need itself")
                if section == "gather" and need in {stage for _, _, stage in needs}:
                    raise fail(
                        at, f"{need!r} is in needs too; a stage is either needed (one trial) or gathered (every trial)"
                    )
            if len({stage for _, _, stage in entries}) != len(entries):
                raise fail((*sloc, section), "a stage is listed twice")
        for key, values in st.grid.items():
            if not values:
                raise fail((*sloc, "grid", key), "a grid entry needs at least one value")
            canon = [json.dumps(v, sort_keys=True) for v in values]
            if len(set(canon)) != len(canon):
                raise fail((*sloc, "grid", key), "grid values must be distinct")
            if key in st.params:
                raise fail((*sloc, "grid", key), f"{key!r} is both in params and in grid; keep one")
        for section in ("params", "grid"):
            for key in getattr(st, section):
                if key in RESERVED_PARAMS:
                    raise fail((*sloc, section, key), f"{key!r} is reserved (the step reads ctx.{key})", key=True)
        for i, exc in enumerate(st.retry_exceptions):
            try:
                resolve_exception(exc)
            except (ImportError, ValueError) as e:
                raise fail((*sloc, "retry_exceptions", i), f"{e}; use a builtin name or module.Class") from None
        fn = check_step(
            step=st.step, params=st.params, grid=st.grid, loc=sloc, fail=fail, listed=tuple(raw.step_modules)
        )
        check_inputs(fn, step=st.step, entries=needs, loc=sloc, fail=fail)
        stages[name] = Stage(
            name=name,
            step=st.step,
            needs=tuple(stage for _, _, stage in needs),
            input_map={name: stage for _, name, stage in needs},
            gather=tuple(st.gather),
            params=dict(st.params),
            grid={k: tuple(v) for k, v in st.grid.items()},
            resources=Resources(
                cpus=st.resources.cpus,
                gpus=st.resources.gpus,
                custom=dict(st.resources.custom),
                actors=st.resources.actors,
            ),
            retries=st.retries,
            retry_exceptions=tuple(st.retry_exceptions),
            max_concurrent=st.max_concurrent,
            exclude=tuple(dict(entry) for entry in st.exclude),
        )

    cycle = find_cycle(stages)
    if cycle:
        raise fail(("stages", cycle[0], "needs"), f"cycle: {' -> '.join(cycle)}")
    for name, stage in stages.items():
        check_exclude(stages, name, stage.exclude, fail)
    for name in stages:
        check_with_step_module(stages, name, fail)
    scales, scale = _study_scales(raw, stages, fail)
    if len(set(raw.seeds)) != len(raw.seeds):
        raise fail(("seeds",), "seeds must be distinct")
    if raw.summary is not None:
        for i, s in enumerate(raw.summary):
            if s not in stages:
                raise fail(("summary", i), f"unknown stage {s!r}; stages are: {', '.join(stages)}")
        summary = tuple(raw.summary)
    else:
        needed = {n for s in stages.values() for n in s.inputs}
        summary = tuple(s for s in stages if s not in needed)
    return Study(
        name=raw.name,
        description=raw.description,
        scale=scale,
        scales=scales,
        seeds=tuple(raw.seeds),
        stages=stages,
        summary=summary,
        path=path.resolve(),
        step_modules=tuple(raw.step_modules),
        max_trials=raw.max_trials,
    )


def _study_scales(
    raw: _StudyModel, stages: Mapping[str, Stage], fail: Callable[..., SpecError]
) -> tuple[tuple[str, ...], str]:
    """(the scales the study's step modules declare in common, its default scale), checked."""
    for name, stage in stages.items():
        try:
            common_scales([stage.step])
        except TypeError as e:
            raise fail(("stages", name, "step"), str(e)) from None
    common = common_scales(s.step for s in stages.values())
    if common == ():
        modules = sorted({s.step.partition(":")[0] for s in stages.values()})
        raise fail(
            ("stages",), f"its step modules ({', '.join(modules)}) declare no scale in common (their SCALES)", key=True
        )
    allowed = common or ()
    if raw.scale is None:
        if not allowed:
            raise fail(
                ("scale",),
                "required field 'scale' is missing: no step module of the study declares its "
                "SCALES, so there is no default",
                key=True,
            )
        return allowed, allowed[0]
    if allowed and raw.scale not in allowed:
        raise fail(("scale",), f"{raw.scale!r} is not a scale; allowed: {', '.join(allowed)}")
    return allowed, raw.scale


def study_scale(study: Study, scale: str | None) -> str:
    """``scale`` (default: the study's own) if the study's step modules declare it, else ``ValueError``
    listing the ones they do."""
    return check_scale(study.scale if scale is None else scale, allowed=study.scales)
