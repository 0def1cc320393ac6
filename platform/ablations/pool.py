"""Evaluation pools: N Ray actors working through a list of items, surviving the loss of actors.

Each item has an id (its index, or its key when the items are a mapping). The pool keeps one item in
flight per actor; when an actor dies (its process killed, its node lost) the pool replaces it and puts
the item it held back at the front of the queue, so the item is redone elsewhere. Results are stored by
item id and a result for an id that is already done is dropped, so every item is counted exactly once
whatever the failures. An exception raised by the work function itself is not a lost actor: it stops
the pool and propagates, naming the item.

Every actor is its own process with its own reservation (CPUs, GPUs, custom resources) and its own
environment variables, so per-process state (a simulator client, torch's thread count) never leaks
between actors. The pool reports throughput and utilisation (busy time / (actors x wall time)).
``PoolMapper`` is how a trial's ``ctx.map`` uses a pool.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import ray

from ablations.runtime import infeasible, needs_of

T = TypeVar("T")
R = TypeVar("R")

WORKER_ENV = "ABLATIONS_POOL_WORKER"


class PoolError(RuntimeError):
    """The pool cannot finish: an item lost its actor too often, or no node can host an actor."""


@dataclass(frozen=True)
class PoolConfig:
    """How many actors a pool runs and what each one reserves."""

    num_workers: int
    """Actors working at once (at most one per item)."""
    num_cpus: float = 1.0
    """CPUs reserved by each actor."""
    num_gpus: float = 0.0
    """GPUs reserved by each actor."""
    resources: Mapping[str, float] = field(default_factory=dict)
    """Custom Ray resources reserved by each actor."""
    env_vars: Mapping[str, str] = field(default_factory=dict)
    """Environment variables of each actor's process (e.g. ``OMP_NUM_THREADS``)."""
    max_attempts: int = 3
    """Attempts per item before the pool gives up on it (an attempt ends when its actor dies)."""

    def __post_init__(self) -> None:
        if self.num_workers < 1:
            raise ValueError(f"PoolConfig.num_workers={self.num_workers}: must be >= 1")
        if self.num_cpus < 0 or self.num_gpus < 0:
            raise ValueError(f"PoolConfig: num_cpus={self.num_cpus}, num_gpus={self.num_gpus}: must be >= 0")
        if self.max_attempts < 1:
            raise ValueError(f"PoolConfig.max_attempts={self.max_attempts}: must be >= 1")


@dataclass(frozen=True)
class PoolStats:
    """What a pool run cost and how well it used its actors."""

    items: int
    """Items completed (each exactly once)."""
    workers: int
    """Actors working at once."""
    restarts: int
    """Actors replaced after they died."""
    requeued: int
    """Item attempts lost with their actor and queued again."""
    duplicates_dropped: int
    """Results that arrived for an item already done (kept at 0 by design; counted to prove it)."""
    wall_s: float
    """Wall time from the first actor created to the last result."""
    busy_s: float
    """Sum over completed items of the time the work function ran."""
    nodes: int = 1
    """Ray nodes whose actors completed items."""

    @property
    def items_per_s(self) -> float:
        return self.items / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def utilisation(self) -> float:
        """Share of the actors' wall time spent in the work function (0..1)."""
        return min(1.0, self.busy_s / (self.workers * self.wall_s)) if self.wall_s > 0 and self.workers else 0.0

    def metrics(self) -> dict[str, float]:
        """The stats as MLflow metrics."""
        return {
            "pool_items": float(self.items),
            "pool_workers": float(self.workers),
            "pool_restarts": float(self.restarts),
            "pool_requeued": float(self.requeued),
            "pool_items_per_s": self.items_per_s,
            "pool_utilisation": self.utilisation,
            "pool_nodes": float(self.nodes),
        }


@dataclass(frozen=True)
class PoolResult(Generic[R]):
    """Results by item id, in the items' order, and the pool's stats."""

    results: Mapping[Hashable, R]
    stats: PoolStats

    def ordered(self) -> list[R]:
        return list(self.results.values())


@ray.remote
class _PoolActor:
    """One worker of a pool: calls the work function on the items it is given."""

    def __init__(self, fn: Callable[[Any], Any], index: int) -> None:
        os.environ[WORKER_ENV] = str(index)
        self._fn = fn

    def run(self, item: Any) -> tuple[Any, float, str]:
        started = time.perf_counter()
        out = self._fn(item)
        return out, time.perf_counter() - started, ray.get_runtime_context().get_node_id()


def run_pool(
    fn: Callable[[T], R],
    items: Sequence[T] | Mapping[Hashable, T],
    *,
    config: PoolConfig,
    on_result: Callable[[Hashable, R], None] | None = None,
) -> PoolResult[R]:
    """Apply a picklable ``fn`` to every item on a pool of actors; see the module docstring.

    ``on_result(item_id, result)`` runs here, once per item, as its result arrives (in no set order):
    how a step counts what is done while the pool works."""
    work: dict[Hashable, T] = dict(items) if isinstance(items, Mapping) else dict(enumerate(items))
    if not work:
        return PoolResult({}, PoolStats(0, 0, 0, 0, 0, 0.0, 0.0))
    problems = infeasible({"pool actor": needs_of(cpus=config.num_cpus, gpus=config.num_gpus, custom=config.resources)})
    if problems:
        raise PoolError(problems[0])
    n = min(config.num_workers, len(work))
    options: dict[str, Any] = {"num_cpus": config.num_cpus, "num_gpus": config.num_gpus, "max_restarts": 0}
    if config.resources:
        options["resources"] = dict(config.resources)
    if config.env_vars:
        options["runtime_env"] = {"env_vars": dict(config.env_vars)}
    # fn is put in the object store once, not pickled again for every actor.
    fn_ref = ray.put(fn)
    created = 0

    def new_actor() -> Any:
        nonlocal created
        created += 1
        return _PoolActor.options(**options).remote(fn_ref, created - 1)

    queue: deque[Hashable] = deque(work)
    done: dict[Hashable, R] = {}
    attempts: dict[Hashable, int] = {}
    inflight: dict[ray.ObjectRef, tuple[int, Hashable]] = {}
    actors: list[Any] = []  # None: retired (no work left for it)
    restarts = requeued = duplicates = 0
    busy = 0.0
    nodes: set[str] = set()

    def submit(slot: int) -> None:
        item_id = queue.popleft()
        attempts[item_id] = attempts.get(item_id, 0) + 1
        inflight[actors[slot].run.remote(work[item_id])] = (slot, item_id)

    started = time.perf_counter()
    try:
        for slot in range(n):
            actors.append(new_actor())
            submit(slot)
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1)
            slot, item_id = inflight.pop(ready[0])
            try:
                out, item_busy, node = ray.get(ready[0])
            except ray.exceptions.RayActorError as e:
                # The actor is gone with the item it held: replace it, redo the item (first in line).
                if attempts[item_id] >= config.max_attempts:
                    raise PoolError(
                        f"item {item_id!r} lost its actor {attempts[item_id]} times (max_attempts); last: {e}"
                    ) from e
                ray.kill(actors[slot], no_restart=True)
                actors[slot] = new_actor()
                restarts += 1
                requeued += 1
                queue.appendleft(item_id)
            except ray.exceptions.RayTaskError as e:
                e.add_note(f"in pool item {item_id!r}")
                raise
            else:
                if item_id in done:
                    duplicates += 1
                else:
                    done[item_id] = out
                    busy += item_busy
                    nodes.add(node)
                    if on_result is not None:
                        on_result(item_id, out)
            if queue:
                submit(slot)
            else:
                # Nothing left for it: free its reservation now. An idle actor holding CPUs while another
                # pool's actor waits for them could deadlock a small machine (each pool waiting on the other).
                ray.kill(actors[slot], no_restart=True)
                actors[slot] = None
    finally:
        for actor in actors:
            if actor is not None:
                ray.kill(actor, no_restart=True)
    wall = time.perf_counter() - started
    stats = PoolStats(
        items=len(done),
        workers=n,
        restarts=restarts,
        requeued=requeued,
        duplicates_dropped=duplicates,
        wall_s=wall,
        busy_s=busy,
        nodes=len(nodes),
    )
    return PoolResult({k: done[k] for k in work}, stats)


def cluster_cpus() -> int:
    """CPUs of every alive node of the connected Ray."""
    return int(sum(n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")))


class PoolMapper:
    """``ctx.map`` inside a trial: an actor pool (``run_pool``).

    The trial's task is blocked while the pool works, so Ray lends its CPUs to the pool's actors. By
    default (``actors=0``) the pool is sized to the trial's reservation: each actor reserves ``cpus /
    num_workers`` and ``gpus / num_workers`` of it (never its custom resources, which name things like
    a robot cell that only the trial holds). With ``actors`` (the stage's ``resources.actors``: a
    number, or ``"auto"`` for every CPU of the cluster) each actor reserves one CPU of its own, placed
    anywhere on the cluster: a pool that grows with the cluster without a change to the study. One
    worker, or one item, runs in process: an actor would only add its start-up time.
    """

    def __init__(
        self, *, cpus: float, gpus: float, on_stats: Callable[[PoolStats], None], actors: int | str = 0
    ) -> None:
        self._cpus, self._gpus, self._on_stats, self._actors = cpus, gpus, on_stats, actors

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_workers: int | None,
        on_done: Callable[[T, R], None] | None = None,
    ) -> list[R]:
        """``on_done(item, result)`` as each item finishes (``run_pool``'s ``on_result``)."""
        work = list(items)
        own = self._actors == "auto" or (isinstance(self._actors, int) and self._actors > 0)
        wanted = num_workers or (cluster_cpus() if self._actors == "auto" else self._actors if own else 0)
        n = min(wanted or max(1, math.floor(self._cpus)), len(work))
        if n <= 1:
            return in_process(fn, work, on_done=on_done)
        threads = 1 if own else max(1, math.floor(self._cpus / n))
        config = PoolConfig(
            num_workers=n,
            num_cpus=1.0 if own else self._cpus / n,
            num_gpus=0.0 if own else self._gpus / n,
            env_vars={"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)},
        )
        out = run_pool(
            fn, work, config=config, on_result=None if on_done is None else lambda i, result: on_done(work[i], result)
        )
        self._on_stats(out.stats)
        return out.ordered()


def in_process(fn: Callable[[T], R], items: Iterable[T], *, on_done: Callable[[T, R], None] | None = None) -> list[R]:
    """``fn`` over the items here, in order, ``on_done`` after each (a map too small for a pool)."""
    out = []
    for item in items:
        out.append(fn(item))
        if on_done is not None:
            on_done(item, out[-1])
    return out
