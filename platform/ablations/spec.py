"""Study YAML -> a validated, frozen ``Study``; every mistake is one line naming file, line and field.

Validation happens entirely at load time, before anything is started: the YAML is read within bounds
(``ablations.studyfile``: size, nesting, alias expansion, UTF-8), the structure by pydantic models, and
each stage's step against its signature (``ablations.stepsig``: the module a study may name, ``ctx``
first, parameter names, required ones, and every value against its type hint and the constraints the
hint carries); the scales are the step modules' (``ablations.scales``). Line numbers come from the
composed YAML node tree, so errors point into the file.
"""
from __future__ import annotations

import builtins
import importlib
import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ablations.inputs import check_inputs, input_entries
from ablations.scales import check_scale, common_scales
from ablations.stepsig import RESERVED_PARAMS, check_step
from ablations.stepsig import import_step as import_step  # re-exported: what the workers import steps by
from ablations.studyfile import StudyFileError, parse_yaml, read_text

_STAGE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")
_MODULE_NAME = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
# A lost worker or node is the cluster's fault, not the step's: rerun the trial (it resumes from its
# checkpoint dir). An exception the step raises is retried only when the stage lists it.
DEFAULT_RETRIES = 2
# Planned trials at most, unless the study raises it (max_trials): far above any real study (the
# largest here plans 25), low enough that a typo'd grid is refused in a second, not after minutes of
# planning gigabytes.
DEFAULT_MAX_TRIALS = 10_000

Loc = tuple[str | int, ...]


class SpecError(ValueError):
    """A study file is invalid; ``str()`` is one line ``file:line: field: what is wrong``."""

    def __init__(self, *, file: Path | str, path: str, message: str, line: int | None = None) -> None:
        self.file = str(file)
        self.path = path
        self.line = line
        self.message = message
        where = f"{self.file}:{line}" if line is not None else self.file
        super().__init__(f"{where}: {path or '<top level>'}: {message}" if path else f"{where}: {message}")


# ----------------------------------------------------------------------------- raw structure (pydantic)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class _ResourcesModel(_Strict):
    cpus: float = Field(1.0, gt=0, description="CPUs reserved per trial (Ray num_cpus).")
    gpus: float = Field(0.0, ge=0, description="GPUs reserved per trial (Ray num_gpus).")
    custom: dict[str, float] = Field(default_factory=dict, description="Custom Ray resources, e.g. robot_cell: 1.")
    actors: int | Literal["auto"] = Field(
        0, description="Pool actors of a trial's ctx.map, 1 CPU each anywhere on the cluster ('auto': one per "
        "CPU of the cluster); 0: the pool shares the trial's own CPUs.")

    @field_validator("actors")
    @classmethod
    def _actors_non_negative(cls, v: int | str) -> int | str:
        if isinstance(v, int) and v < 0:
            raise ValueError("must be an integer >= 0 or 'auto'")
        return v


class _StageModel(_Strict):
    step: str = Field(description="Import path 'module:function' of the step.")
    needs: list[str] | dict[str, str] = Field(
        default_factory=list, description="Upstream stages, each read by its own name, or {input: stage}.")
    gather: list[str] = Field(default_factory=list,
                              description="Upstream stages every trial of which (same seed) feeds each trial.")
    params: dict[str, Any] = Field(default_factory=dict, description="Fixed keyword parameters.")
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="Lists whose product gives the trials.")
    resources: _ResourcesModel = Field(default_factory=_ResourcesModel)
    retries: int = Field(DEFAULT_RETRIES, ge=0, description="Retries of a trial whose worker or node was lost.")
    retry_exceptions: list[str] = Field(default_factory=list,
                                        description="Exception class names the step raises that are retried too.")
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
    step_modules: list[str] = Field(default_factory=list,
                                    description="Modules (or packages) outside the project that steps may come from.")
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


# ----------------------------------------------------------------------------- validated study


@dataclass(frozen=True)
class Resources:
    """What one trial of a stage reserves on the cluster."""

    cpus: float = 1.0
    """CPUs per trial (Ray ``num_cpus``); ``ctx.cpus`` is this rounded down, at least 1."""
    gpus: float = 0.0
    """GPUs per trial (Ray ``num_gpus``)."""
    custom: Mapping[str, float] = field(default_factory=dict)
    """Custom Ray resources, e.g. ``{"robot_cell": 1}``."""
    actors: int | str = 0
    """Actors of a trial's ``ctx.map`` pool, each reserving 1 CPU of its own anywhere on the cluster
    (the trial's own CPUs are lent to them while it waits); ``"auto"``: one per CPU of the cluster; 0:
    the pool shares the trial's CPUs, one actor per CPU."""

    def __post_init__(self) -> None:
        if self.cpus <= 0:
            raise ValueError(f"resources.cpus={self.cpus}: must be > 0")
        if self.gpus < 0:
            raise ValueError(f"resources.gpus={self.gpus}: must be >= 0")


@dataclass(frozen=True)
class Stage:
    """One stage of a study: a step function, its fixed params, a grid, and how to run it."""

    name: str
    """Stage name, unique in the study."""
    step: str
    """Import path ``module:function``."""
    needs: tuple[str, ...]
    """Upstream stage names."""

    params: Mapping[str, Any]
    """Fixed keyword parameters."""
    grid: Mapping[str, tuple[Any, ...]]
    """Parameter -> values; the cartesian product gives one trial each."""
    resources: Resources
    """Per-trial reservation."""
    retries: int = DEFAULT_RETRIES
    """Ray ``max_retries``: reruns after a lost worker or node (and after the listed exceptions)."""
    retry_exceptions: tuple[str, ...] = ()
    """Exception class names (builtin or ``module.Class``) the step raises that are retried too; any other
    exception fails the trial at once."""
    max_concurrent: int | None = None
    """Driver-enforced bound on running trials of this stage."""
    exclude: tuple[Mapping[str, Any], ...] = ()
    """Trials left out of the plan: one whose labels (grid values along its lineage, ``seed``) match every
    item of one of these mappings, e.g. ``{top_n: 1}`` where a variant cannot differ at n = 1."""
    gather: tuple[str, ...] = ()
    """Upstream stages whose every trial of the same seed feeds each trial of this one (e.g. an evaluation
    of the teachers and students of every grid point at once); the step finds them by ``ctx.gathered``."""
    input_map: Mapping[str, str] = field(default_factory=dict)
    """Input name -> needed stage: the step reads the stage's trial as ``ctx.upstream(input)``
    (``ablations.inputs``); a list of needs in the file maps each stage to its own name."""

    def input_name(self, stage: str) -> str:
        """The name the step reads needed ``stage`` by (its own where the map does not rename it)."""
        return next((name for name, s in self.input_map.items() if s == stage), stage)

    @property
    def inputs(self) -> tuple[str, ...]:
        """Every upstream stage: ``needs`` then ``gather``."""
        return (*self.needs, *self.gather)


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    name: str
    """Sweep / MLflow experiment name."""
    description: str
    """Free text."""
    scale: str
    """Default scale preset passed as ``ctx.scale``."""
    seeds: tuple[int, ...]
    """Every root trial runs once per seed."""
    stages: Mapping[str, Stage]
    """Stages in file order."""
    summary: tuple[str, ...]
    """Stages whose results form the final table."""
    path: Path
    """The file it was loaded from."""
    step_modules: tuple[str, ...] = ()
    """Modules (or packages) outside the project that its steps may come from."""
    max_trials: int = DEFAULT_MAX_TRIALS
    """The most trials its plan may have (``ablations.plan`` refuses more)."""
    scales: tuple[str, ...] = ()
    """The scales its step modules declare in common (``ablations.scales``); ``()``: any name."""

    def downstream(self, stage: str) -> set[str]:
        """``stage`` and every stage that (transitively) needs it."""
        out = {stage}
        changed = True
        while changed:
            changed = False
            for s in self.stages.values():
                if s.name not in out and out.intersection(s.inputs):
                    out.add(s.name)
                    changed = True
        return out

    def topological(self) -> list[str]:
        """Stage names so that every stage comes after its needs (file order among equals)."""
        done: list[str] = []
        while len(done) < len(self.stages):
            for s in self.stages.values():
                if s.name not in done and all(n in done for n in s.inputs):
                    done.append(s.name)
                    break
        return done


# ----------------------------------------------------------------------------- helpers


def format_loc(loc: Loc) -> str:
    """``('stages', 'teacher', 'grid', 'lf', 1)`` -> ``stages.teacher.grid.lf[1]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


class _Locator:
    """Maps a field path to a 1-based line in the YAML file, using the composed node tree."""

    def __init__(self, root: yaml.Node | None) -> None:
        self.root = root

    def line(self, loc: Loc, *, key: bool = False) -> int | None:
        """Line of the value at ``loc`` (of its key if ``key``); for a missing entry, of its owner's key."""
        node = self.root
        if node is None:
            return None
        owner_line = node.start_mark.line + 1
        for i, part in enumerate(loc):
            found: tuple[yaml.Node, yaml.Node] | None = None
            if isinstance(node, yaml.MappingNode):
                found = next(
                    ((k, v) for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == str(part)), None
                )
            elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
                found = (node.value[part], node.value[part])
            if found is None:
                return owner_line
            if key and i == len(loc) - 1:
                return found[0].start_mark.line + 1
            owner_line = found[0].start_mark.line + 1
            node = found[1]
        return node.start_mark.line + 1


def _find_duplicate_key(node: yaml.Node | None, loc: Loc = ()) -> tuple[Loc, int] | None:
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for k, v in node.value:
            name = k.value if isinstance(k, yaml.ScalarNode) else str(k)
            if name in seen:
                return (*loc, name), k.start_mark.line + 1
            seen.add(name)
            found = _find_duplicate_key(v, (*loc, name))
            if found:
                return found
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            found = _find_duplicate_key(v, (*loc, i))
            if found:
                return found
    return None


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
    where = _Locator(root)

    def fail(loc: Loc, message: str, *, key: bool = False) -> SpecError:
        return SpecError(file=path, path=format_loc(loc), line=where.line(loc, key=key), message=message)

    if not isinstance(data, dict):
        raise fail((), "a study file is a mapping with at least 'name' and 'stages'")
    dup = _find_duplicate_key(root)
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
                    raise fail(at, f"{need!r} is in needs too; a stage is either needed (one trial) or gathered "
                                      "(every trial)")  # fmt: skip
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
        fn = check_step(step=st.step, params=st.params, grid=st.grid, loc=sloc, fail=fail,
                        listed=tuple(raw.step_modules))  # fmt: skip
        check_inputs(fn, step=st.step, entries=needs, loc=sloc, fail=fail)
        stages[name] = Stage(
            name=name,
            step=st.step,
            needs=tuple(stage for _, _, stage in needs),
            input_map={name: stage for _, name, stage in needs},
            gather=tuple(st.gather),
            params=dict(st.params),
            grid={k: tuple(v) for k, v in st.grid.items()},
            resources=Resources(cpus=st.resources.cpus, gpus=st.resources.gpus, custom=dict(st.resources.custom),
                                actors=st.resources.actors),
            retries=st.retries,
            retry_exceptions=tuple(st.retry_exceptions),
            max_concurrent=st.max_concurrent,
            exclude=tuple(dict(entry) for entry in st.exclude),
        )

    cycle = _find_cycle(stages)
    if cycle:
        raise fail(("stages", cycle[0], "needs"), f"cycle: {' -> '.join(cycle)}")
    for name, stage in stages.items():
        _check_exclude(stages, name, stage.exclude, fail)
    for name, stage in stages.items():
        _check_with_step_module(stages, name, fail)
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


def _lineage_grid(stages: Mapping[str, Stage], name: str) -> dict[str, list[Any]]:
    """The grid values a trial of ``name`` carries: its own grid's and its needed ancestors'."""
    out: dict[str, list[Any]] = {}
    known: dict[str, set[str]] = {}  # canonical JSON of the values kept: linear in a long grid, not quadratic
    pending, seen = [name], set()
    while pending:
        current = pending.pop()
        if current in seen:
            continue
        seen.add(current)
        for key, values in stages[current].grid.items():
            kept, canon = out.setdefault(key, []), known.setdefault(key, set())
            for v in values:
                text = json.dumps(v, sort_keys=True)
                if text not in canon:
                    canon.add(text)
                    kept.append(v)
        pending.extend(stages[current].needs)
    return out


def _check_with_step_module(stages: Mapping[str, Stage], name: str, fail: Callable[..., SpecError]) -> None:
    """A step module may define ``check_stage(*, step, params, grid, needs, cpus, gather, grids) -> (field,
    message) | None`` (``step``: the function's name; ``needs``: each needed (by input name) or gathered
    stage's step path;
    ``gather``: the gathered ones; ``grids``: the grid values each of them carries along its lineage;
    ``field`` a dotted path in the stage, e.g. ``params.models``): what the step would refuse is refused
    when the file loads."""
    stage = stages[name]
    module_name, _, function = stage.step.partition(":")
    hook = getattr(importlib.import_module(module_name), "check_stage", None)
    if hook is None:
        return
    # keyed as the step reads them: a needed stage by its input name, a gathered one by its stage name
    read_as = {n: (stage.input_name(n) if n in stage.needs else n) for n in stage.inputs}
    problem = hook(step=function, params=dict(stage.params), grid={k: list(v) for k, v in stage.grid.items()},
                   needs={read_as[n]: stages[n].step for n in stage.inputs}, cpus=stage.resources.cpus,
                   gather=tuple(stage.gather), grids={read_as[n]: _lineage_grid(stages, n) for n in stage.inputs})
    if problem:
        field_path, message = problem
        loc: Loc = ("stages", name, *(int(p) if p.isdigit() else p for p in field_path.split(".")))
        raise fail(loc, f"{stage.step}: {message}")


def _check_exclude(
    stages: Mapping[str, Stage], name: str, exclude: tuple[Mapping[str, Any], ...], fail: Callable[..., SpecError]
) -> None:
    """Every ``exclude`` item names grid values this stage's trials carry, each one a value its grid has."""
    values: dict[str, set[str]] = {"seed": set()}
    for key, grid in _lineage_grid(stages, name).items():
        values[key] = {json.dumps(v, sort_keys=True) for v in grid}
    for i, entry in enumerate(exclude):
        loc = ("stages", name, "exclude", i)
        if not entry:
            raise fail(loc, "an empty mapping would leave out every trial; name grid values, e.g. {top_n: 1}")
        for key, value in entry.items():
            if key not in values:
                allowed = ", ".join(sorted(values))
                raise fail((*loc, key), f"{key!r} is not a grid parameter of this stage or its upstreams; allowed: {allowed}", key=True)
            if key != "seed" and json.dumps(value, sort_keys=True) not in values[key]:
                raise fail((*loc, key), f"{value!r} is not among the grid values of {key!r}, so it excludes nothing")


def _find_cycle(stages: Mapping[str, Stage]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(name: str) -> list[str] | None:
        state[name] = 1
        stack.append(name)
        for need in stages[name].inputs:
            if state.get(need) == 1:
                return [*stack[stack.index(need):], need]
            if need not in state:
                found = visit(need)
                if found:
                    return found
        stack.pop()
        state[name] = 2
        return None

    for name in stages:
        if name not in state:
            found = visit(name)
            if found:
                return found
    return None


def _study_scales(raw: _StudyModel, stages: Mapping[str, Stage], fail: Callable[..., SpecError]) -> tuple[tuple[str, ...], str]:
    """(the scales the study's step modules declare in common, its default scale), checked."""
    for name, stage in stages.items():
        try:
            common_scales([stage.step])
        except TypeError as e:
            raise fail(("stages", name, "step"), str(e)) from None
    common = common_scales(s.step for s in stages.values())
    if common == ():
        modules = sorted({s.step.partition(":")[0] for s in stages.values()})
        raise fail(("stages",), f"its step modules ({', '.join(modules)}) declare no scale in common (their SCALES)",
                   key=True)  # fmt: skip
    allowed = common or ()
    if raw.scale is None:
        if not allowed:
            raise fail(("scale",), "required field 'scale' is missing: no step module of the study declares its "
                                   "SCALES, so there is no default", key=True)  # fmt: skip
        return allowed, allowed[0]
    if allowed and raw.scale not in allowed:
        raise fail(("scale",), f"{raw.scale!r} is not a scale; allowed: {', '.join(allowed)}")
    return allowed, raw.scale


def study_scale(study: Study, scale: str | None) -> str:
    """``scale`` (default: the study's own) if the study's step modules declare it, else ``ValueError``
    listing the ones they do."""
    return check_scale(study.scale if scale is None else scale, allowed=study.scales)
