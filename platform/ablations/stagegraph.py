"""The checks of a study that look across its stages: cycles of needs, ``exclude`` items against the grid
values a stage's trials carry, and a step module's own ``check_stage`` hook."""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Mapping
from typing import Any

from ablations.study import SpecError, Stage

Loc = tuple[str | int, ...]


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


def check_with_step_module(stages: Mapping[str, Stage], name: str, fail: Callable[..., SpecError]) -> None:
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
    problem = hook(
        step=function,
        params=dict(stage.params),
        grid={k: list(v) for k, v in stage.grid.items()},
        needs={read_as[n]: stages[n].step for n in stage.inputs},
        cpus=stage.resources.cpus,
        gather=tuple(stage.gather),
        grids={read_as[n]: _lineage_grid(stages, n) for n in stage.inputs},
    )
    if problem:
        field_path, message = problem
        loc: Loc = ("stages", name, *(int(p) if p.isdigit() else p for p in field_path.split(".")))
        raise fail(loc, f"{stage.step}: {message}")


def check_exclude(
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
                message = f"{key!r} is not a grid parameter of this stage or its upstreams; allowed: {allowed}"
                raise fail((*loc, key), message, key=True)
            if key != "seed" and json.dumps(value, sort_keys=True) not in values[key]:
                raise fail((*loc, key), f"{value!r} is not among the grid values of {key!r}, so it excludes nothing")


def find_cycle(stages: Mapping[str, Stage]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(name: str) -> list[str] | None:
        state[name] = 1
        stack.append(name)
        for need in stages[name].inputs:
            if state.get(need) == 1:
                return [*stack[stack.index(need) :], need]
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
