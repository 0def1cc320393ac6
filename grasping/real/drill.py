"""``FaultDrill``: any cell, with chosen faults raised at chosen picks, to rehearse the fault path.

A real cell faults rarely and at unplanned moments; the code that must then stop a job, keep its picks
and resume it later deserves a rehearsal. ``FaultDrill`` wraps a cell built from an import path (the
pybullet cell, or the real one during a supervised drill) and raises ``CellFault(kind)`` instead of
executing the pick numbered in ``fault_at_picks`` (counted over the drill's life, from 0), exactly as the
arm would report a protective stop: the pick is not executed and not counted. Everything else passes
through. Built from plain keyword arguments, so a cell service config can name it.
"""

from __future__ import annotations

import pkgutil
from collections.abc import Sequence
from typing import Any

from grasping.cell import Cell
from grasping.geometry import Workspace
from grasping.real.faults import CellFault, FaultKind
from grasping.types import Grasp, Observation, PickOutcome


def build_cell(factory: str, kwargs: dict[str, Any] | None = None) -> Cell:
    """The cell ``factory(**kwargs)``, ``factory`` an import path ``module:callable`` (dots allowed after ':')."""
    if ":" not in factory:
        raise ValueError(f"cell factory {factory!r}: write 'package.module:Callable'")
    try:
        obj = pkgutil.resolve_name(factory)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"cell factory {factory!r} cannot be imported: {exc}") from None
    if not callable(obj):
        raise ValueError(f"cell factory {factory!r} is not callable")
    return obj(**(kwargs or {}))


class FaultDrill:
    """``FaultDrill(factory='grasping.sim.cell:SimCell', kwargs={'seed': 0}, fault_at_picks=[3])``."""

    def __init__(
        self,
        *,
        factory: str,
        kwargs: dict[str, Any] | None = None,
        fault_at_picks: Sequence[int] = (),
        kind: str = FaultKind.PROTECTIVE_STOP.value,
    ) -> None:
        if isinstance(fault_at_picks, (str, bytes)) or not all(
            isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in fault_at_picks
        ):
            raise ValueError(f"FaultDrill fault_at_picks={fault_at_picks!r}: must be a list of pick numbers >= 0")
        try:
            self.kind = FaultKind(kind)
        except ValueError:
            raise ValueError(f"FaultDrill kind={kind!r}: allowed: {[k.value for k in FaultKind]}") from None
        self.inner = build_cell(factory, kwargs)
        self.fault_at = frozenset(fault_at_picks)
        self.pick_calls = 0
        self.faults_raised = 0

    @property
    def workspace(self) -> Workspace:
        return self.inner.workspace

    def __enter__(self) -> FaultDrill:
        self.inner.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.inner.__exit__(*exc)

    def observe(self) -> Observation:
        return self.inner.observe()

    def pick(self, grasp: Grasp) -> PickOutcome:
        n = self.pick_calls
        self.pick_calls += 1
        if n in self.fault_at:
            self.faults_raised += 1
            raise CellFault(self.kind, f"drill: {self.kind.value} at pick {n}", detail={"drill": True, "pick_call": n})
        return self.inner.pick(grasp)

    def reset_scene(self) -> None:
        self.inner.reset_scene()

    def home(self) -> None:
        self.inner.home()

    def stop(self) -> None:
        self.inner.stop()

    def status(self) -> dict[str, Any]:
        return {
            **self.inner.status(),
            "drill": {
                "pick_calls": self.pick_calls,
                "faults_raised": self.faults_raised,
                "fault_at_picks": sorted(self.fault_at),
                "kind": self.kind.value,
            },
        }
