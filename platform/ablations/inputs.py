"""The inputs a step reads and the stages a study feeds them from, so that stage names are the study's own.

A step reads an upstream trial by an input name: ``ctx.upstream("teacher")``. It may declare the names it
reads as the function's attribute ``step_inputs``, a mapping of input name -> required (a science package
sets it with a decorator of its own). A stage's ``needs`` is a list of stages, each read under its own
name, or a mapping ``{input: stage}`` that feeds the input from a stage of any name. For a step that
declares its inputs, every name given must be one of them and every required one must be given; a step
that declares none reads its needed stages under whatever names they are given (its parameters may name
them, as an evaluation's ``models`` do).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

Loc = tuple[str | int, ...]


def declared_inputs(fn: Callable[..., Any]) -> Mapping[str, bool] | None:
    """The step's ``step_inputs`` (input name -> required), or None where it declares none."""
    declared = getattr(fn, "step_inputs", None)
    if declared is None:
        return None
    if not isinstance(declared, Mapping) or not all(
        isinstance(k, str) and isinstance(v, bool) for k, v in declared.items()
    ):
        raise TypeError(f"step_inputs = {declared!r}: a step declares its inputs as a mapping of name -> required")
    return declared


def input_entries(needs: list[str] | Mapping[str, str], loc: Loc) -> list[tuple[Loc, str, str]]:
    """(location in the file, input name, stage) of each entry of a stage's ``needs``, list or mapping."""
    if isinstance(needs, Mapping):
        return [((*loc, name), name, stage) for name, stage in needs.items()]
    return [((*loc, i), stage, stage) for i, stage in enumerate(needs)]


def check_inputs(
    fn: Callable[..., Any], *, step: str, entries: list[tuple[Loc, str, str]], loc: Loc, fail: Callable[..., Exception]
) -> None:
    """Every input ``entries`` name is one ``fn`` declares, and every one it requires is given."""
    try:
        declared = declared_inputs(fn)
    except TypeError as e:
        raise fail((*loc, "step"), f"{step}: {e}") from None
    if declared is None:
        return
    required = [n for n, needed in declared.items() if needed]
    optional = [n for n, needed in declared.items() if not needed]
    allowed = ", ".join(required) or "none"
    if optional:
        allowed += f" (optional: {', '.join(optional)})"
    for where, name, _ in entries:
        if name not in declared:
            message = f"{step} has no input {name!r}; its inputs: {allowed} (a stage of another name feeds one by "
            raise fail(where, message + "needs: {INPUT: STAGE})", key=isinstance(where[-1], str))
    given = {name for _, name, _ in entries}
    for name in required:
        if name not in given:
            message = f"{step} reads input {name!r}: give the stage it comes from, in needs as {name!r} or as "
            raise fail((*loc, "needs"), message + f"{{{name}: STAGE}}; its inputs: {allowed}", key=True)
