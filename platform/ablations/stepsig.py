"""A stage's step checked against its signature, when the study file loads: what the step takes and what
each of its parameters allows.

A step is ``step(ctx, **params)``: the trial's context first, then keyword parameters. The stage's
``params`` and ``grid`` must name parameters it has and give every one it requires; each value must fit
the parameter's type hint, checked by pydantic in strict JSON mode (``float`` takes ints, ``int`` does
not take ``"3"``). A hint may carry its constraints (PEP 593), e.g. ``Annotated[float, Interval(gt=0,
le=1)]`` or ``Annotated[int, Ge(1)]`` with ``annotated_types``' constraint types: a value out of range is
refused here with the allowed range, so the step need not check it again. Before anything is imported
the step's module must be one a study may name (``ablations.stepcheck``).
"""

from __future__ import annotations

import importlib
import inspect
import json
import re
import types
import typing
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal

from pydantic import TypeAdapter, ValidationError

from ablations.stepcheck import step_module_problem

Loc = tuple[str | int, ...]
# Names a step never receives as a keyword: the platform passes them through ctx.
RESERVED_PARAMS: frozenset[str] = frozenset({"ctx", "seed", "scale"})
_STEP_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
_BOUNDS = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="), ("multiple_of", "a multiple of"))


def import_step(path: str) -> Callable[..., Any]:
    """Import ``module:function``; raises ``ImportError``/``TypeError`` with a readable message."""
    module_name, _, attr = path.partition(":")
    module = importlib.import_module(module_name)
    try:
        fn = getattr(module, attr)
    except AttributeError:
        raise ImportError(f"module {module_name!r} has no attribute {attr!r}") from None
    if not callable(fn):
        raise TypeError(f"{path} is not a function (it is {type(fn).__name__!r})")
    return fn


def _type_hints(fn: Callable[..., Any]) -> dict[str, Any]:
    try:
        return typing.get_type_hints(fn, include_extras=True)  # extras: the constraints of Annotated hints
    except Exception:  # noqa: BLE001 - an unresolvable hint only disables checking of that parameter
        hints: dict[str, Any] = {}
        for name, p in inspect.signature(fn).parameters.items():
            ann = p.annotation
            if ann is inspect.Parameter.empty:
                continue
            if isinstance(ann, str):
                try:
                    ann = eval(ann, getattr(fn, "__globals__", {}))  # noqa: S307 - the module's own hint
                except Exception:  # noqa: BLE001
                    continue
            hints[name] = ann
        return hints


def _adapter(annotation: Any) -> TypeAdapter | None:
    """pydantic's validator of ``annotation``, or None for a hint it cannot build a schema for."""
    try:
        return TypeAdapter(annotation)
    except Exception:  # noqa: BLE001 - a hint pydantic cannot build a schema for is not checked
        return None


def _check_value(adapter: TypeAdapter | None, value: Any) -> str | None:
    """None if ``value`` fits the adapter's type (strict JSON mode), else pydantic's short message."""
    if adapter is None:
        return None
    try:
        adapter.validate_json(json.dumps(value), strict=True)
    except ValidationError as e:
        return e.errors()[0]["msg"]
    return None


def _constraint_words(meta: Any) -> list[str]:
    """``['> 0', '<= 1']`` for ``Interval(gt=0, le=1)`` (or ``Gt``, ``Ge``, ... ``MinLen``, pydantic's
    ``Field`` constraints: anything with those attributes)."""
    words = [f"{sym} {getattr(meta, name)!r}" for name, sym in _BOUNDS if getattr(meta, name, None) is not None]
    for name, what in (("min_length", "at least"), ("max_length", "at most")):
        if getattr(meta, name, None) is not None:
            words.append(f"{what} {getattr(meta, name)} long")
    return words


def describe_hint(annotation: Any) -> str:
    """A parameter's hint as its allowed values read: ``float > 0 and <= 1``, ``int | None``, ``'a' or
    'b'``, ``list[int >= 1] at least 1 long``."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        words = [w for meta in annotation.__metadata__ for w in _constraint_words(meta)]
        base = describe_hint(args[0])
        return f"{base} {' and '.join(words)}" if words else base
    if origin is Literal:
        return " or ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else describe_hint(a) for a in args)
    if origin is not None and args:
        return f"{getattr(origin, '__name__', str(origin))}[{', '.join(describe_hint(a) for a in args)}]"
    return getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")


def check_step(
    *,
    step: str,
    params: Mapping[str, Any],
    grid: Mapping[str, list[Any]],
    loc: Loc,
    fail: Callable[..., Exception],
    listed: tuple[str, ...],
) -> Callable[..., Any]:
    """The step function of a stage at ``loc``, once its path, module, signature and every value of its
    ``params`` and ``grid`` are checked; ``fail(loc, message, key=...)`` makes the error raised."""
    if not _STEP_PATH.match(step):
        raise fail((*loc, "step"), f"{step!r} is not an import path; write 'package.module:function'")
    # Before the import: a module that is not the project's (or listed) must not even be imported.
    problem = step_module_problem(step.partition(":")[0], listed=listed)
    if problem:
        raise fail((*loc, "step"), f"{step}: {problem}")
    try:
        fn = import_step(step)
    except Exception as e:  # noqa: BLE001 - any import-time failure of user code is a spec error
        raise fail((*loc, "step"), f"cannot import {step}: {type(e).__name__}: {e}") from None
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        raise fail(
            (*loc, "step"), f"{step}: its signature cannot be read, so it cannot be checked to be a step(ctx, ...)"
        ) from None
    ps = list(sig.parameters.values())
    if not ps or ps[0].name != "ctx" or ps[0].kind not in (ps[0].POSITIONAL_ONLY, ps[0].POSITIONAL_OR_KEYWORD):
        first = f"its first parameter is {ps[0].name!r}" if ps else "it takes no parameters"
        raise fail(
            (*loc, "step"),
            f"{step} is not a step: {first}; a step is step(ctx, ...), the trial's "
            "context first, then keyword parameters",
        )
    by_name = {p.name: p for p in ps[1:] if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in ps)
    hints = _type_hints(fn)
    given: dict[str, list[tuple[Loc, Any]]] = {}
    for key, value in params.items():
        given[key] = [((*loc, "params", key), value)]
    for key, values in grid.items():
        given[key] = [((*loc, "grid", key, i), v) for i, v in enumerate(values)]
    for key, entries in given.items():
        if key not in by_name:
            if takes_kwargs:
                continue
            allowed = ", ".join(by_name) or "none"
            raise fail(entries[0][0][:4], f"{step} has no parameter {key!r}; its parameters: {allowed}", key=True)
        if key in hints:
            adapter = _adapter(hints[key])  # one per parameter: a long grid checks every value with it
            for where, value in entries:
                problem = _check_value(adapter, value)
                if problem:
                    hint = describe_hint(hints[key])
                    raise fail(where, f"{value!r} does not fit {key}: {hint} of {step} ({problem})")
    for p in ps[1:]:
        if p.kind is p.POSITIONAL_ONLY and p.default is p.empty:
            raise fail((*loc, "step"), f"{step}: positional-only parameter {p.name!r} cannot be passed")
        if p.name in RESERVED_PARAMS and p.default is p.empty and p.kind is not p.VAR_POSITIONAL:
            raise fail((*loc, "step"), f"{step}: drop parameter {p.name!r}; the platform gives it as ctx.{p.name}")
        if p.name in by_name and p.default is p.empty and p.name not in given:
            raise fail(loc, f"{step} requires parameter {p.name!r}; give it in params or grid", key=True)
    return fn
