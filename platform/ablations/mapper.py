"""How ``ctx.map`` spreads a step's work (``ablations.context``): the ``Mapper`` seam, where the actor pool
of a Ray worker plugs in (``ablations.pool.PoolMapper``), and ``InProcessMapper``, the work done here, in
order, for a ctx built outside a worker."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Protocol, TypeVar

from ablations.pool import in_process

__all__ = ["InProcessMapper", "Mapper"]

T = TypeVar("T")
R = TypeVar("R")


class Mapper(Protocol):
    """How ``ctx.map`` spreads work; ``on_done(item, result)`` as each item finishes."""

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_workers: int | None,
        on_done: Callable[[T, R], None] | None = None,
    ) -> list[R]: ...


class InProcessMapper:
    """Runs ``fn`` over the items here, in order (no Ray: a ctx built outside a worker)."""

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_workers: int | None,
        on_done: Callable[[T, R], None] | None = None,
    ) -> list[R]:
        return in_process(fn, items, on_done=on_done)
