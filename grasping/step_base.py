"""What every step function shares: its start (threads, scale), its seeds, where a model is logged, the
constrained types of its parameters, and the declarations of the inputs and the parts of the scale it
reads (``inputs``, ``reads``): a study file is checked against the first, the trial keys cover the second."""

from __future__ import annotations

import contextvars
import dataclasses
import functools
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import numpy as np
import torch
from annotated_types import Ge, Interval

from grasping.context import StepContext
from grasping.presets import Scale, scale as scale_named

# A parameter's constraints live in its signature: the platform checks a study's values against them when
# the file loads (naming the file's line and the range), so the steps do not check them again.
Fraction = Annotated[float, Interval(gt=0, le=1)]
"""A share of a set, in (0, 1]."""
Count = Annotated[int, Ge(1)]
"""A number of things, at least one."""
Replicate = Annotated[int, Ge(0)]
"""A replicate index; 0 is the trial as it was before replicates existed."""

ALIAS_CODES = {
    "label_fraction": "f",
    "angles_sampled": "k",
    "top_n": "n",
    "replicate": "r",
    "weighting": "w",
    "label_draw": "d",
}
"""How the steps' grid parameters are shortened in registered models' aliases (``ablations.registry``):
``student[label_fraction=0.1,angles_sampled=16,seed=0]`` is ``...-student@f0_1-k16``."""

F = TypeVar("F", bound=Callable[..., Any])
SCALE_PARTS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Scale))
"""The parts of a ``Scale`` a step may read (``name`` it always may: the keys hash it anyway)."""
_READING: contextvars.ContextVar[tuple[str, frozenset[str]] | None] = contextvars.ContextVar("reading", default=None)

MODEL_FILE = "model/model.pt"
"""The artifact path of a trained network (``grasping.learning.persist``'s file)."""


def begin(ctx: StepContext) -> Scale:
    """Start a step: one torch thread per CPU the trial was given (two cores shared by several workers
    must not be oversubscribed); the scale it runs at, as far as the step declares reading it (``reads``)."""
    torch.set_num_threads(max(1, int(ctx.cpus)))
    scale = scale_named(ctx.scale)
    reading = _READING.get()
    return scale if reading is None else _Declared(scale, step=reading[0], parts=reading[1])  # type: ignore[return-value]


class _Declared:
    """A ``Scale`` whose parts the step did not declare raise: what its trial keys do not cover it cannot read."""

    def __init__(self, scale: Scale, *, step: str, parts: frozenset[str]) -> None:
        self._scale, self._step, self._parts = scale, step, parts

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # not a part (and, while unpickling, before __init__ has run)
            raise AttributeError(name)
        if name in SCALE_PARTS and name != "name" and name not in self._parts:
            raise AttributeError(
                f"{self._step} reads scale part {name!r}, which its @reads does not declare "
                f"({', '.join(sorted(self._parts))}): declare it, so that its trial keys cover it"
            )
        return getattr(self._scale, name)


def derived_seed(ctx: StepContext, *salt: int) -> int:
    """A seed for one use within a trial: the trial's seed and ``salt`` through a SeedSequence."""
    return int(np.random.SeedSequence([int(ctx.seed), *salt]).generate_state(1)[0] % 2**31)


def inputs(*required: str, optional: tuple[str, ...] = ()) -> Callable[[F], F]:
    """Declare the upstream inputs a step reads by ``ctx.upstream(name)`` (``optional``: ones it does
    without), as the function's ``step_inputs``: a study file maps its stages to them, and one that
    leaves a required input out or names one the step does not read is refused when it loads."""

    def declare(fn: F) -> F:
        fn.step_inputs = {**{n: True for n in required}, **{n: False for n in optional}}  # type: ignore[attr-defined]
        return fn

    return declare


def reads(*parts: str, via_inputs: tuple[str, ...] = ()) -> Callable[[F], F]:
    """Declare the parts of the scale (fields of ``Scale``) a step reads, as its ``scale_parts``: they, and
    only they, go into its trial keys (``grasping.studies.scale_fingerprint``), so that re-sizing a part
    keeps the finished runs of every step that does not read it; and ``begin`` gives the step a scale whose
    other parts raise. ``via_inputs``: parts it also reads that the keys of its required inputs cover (a
    student labels as its teacher and labeller did), not hashed again."""
    unknown = sorted(set(parts).union(via_inputs) - set(SCALE_PARTS))
    if unknown:
        raise TypeError(f"reads({', '.join(unknown)}): not parts of a Scale; its parts: {', '.join(SCALE_PARTS)}")

    def declare(fn: F) -> F:
        allowed = frozenset(parts).union(via_inputs)

        @functools.wraps(fn)
        def step(ctx: StepContext, *args: Any, **kwargs: Any) -> Any:
            token = _READING.set((fn.__name__, allowed))
            try:
                return fn(ctx, *args, **kwargs)
            finally:
                _READING.reset(token)

        step.scale_parts = frozenset(parts)  # type: ignore[attr-defined]
        step.scale_parts_via_inputs = frozenset(via_inputs)  # type: ignore[attr-defined]
        return step  # type: ignore[return-value]

    return declare
