"""A batching service: one Ray actor that answers many callers with few calls of a batch function.

A trial's pool actors each ask for one answer at a time (one heightmap's grasp, say); on a GPU node it
pays to gather those requests and answer them with one call over the whole batch. ``serve(factory)``
starts one actor that builds ``fn = factory()`` once (a model loaded on the node's GPU) and, while
requests wait, calls ``fn(items) -> results`` on up to ``max_batch`` items at once. It returns a
picklable ``Served`` handle: ``handle(items) -> results`` from any process of the cluster (the pool's
actors receive it with their work function). The service knows nothing of what it computes.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import ray


@ray.remote
class _BatchServer:
    """Gathers the items of concurrent ``submit`` calls into batches of at most ``max_batch``."""

    def __init__(self, factory: Callable[[], Callable[[list], list]], max_batch: int, max_wait_s: float) -> None:
        self._fn = factory()
        self._max_batch, self._max_wait_s = max_batch, max_wait_s
        self._queue: asyncio.Queue | None = None
        self._worker: asyncio.Task | None = None
        self.batches: list[int] = []
        """Sizes of the batches the function was called with (what batching achieved)."""

    async def submit(self, items: list) -> list:
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._worker = asyncio.get_running_loop().create_task(self._serve())
        done: asyncio.Future = asyncio.get_running_loop().create_future()
        await self._queue.put((items, done))
        return await done

    async def _serve(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            pending = [await self._queue.get()]
            count = len(pending[0][0])
            deadline = loop.time() + self._max_wait_s
            # Take what is already waiting, then wait a moment for more, up to a full batch.
            while count < self._max_batch:
                timeout = deadline - loop.time()
                try:
                    nxt = (
                        self._queue.get_nowait() if timeout <= 0 else await asyncio.wait_for(self._queue.get(), timeout)
                    )
                except (TimeoutError, asyncio.QueueEmpty):
                    break
                pending.append(nxt)
                count += len(nxt[0])
            batch = [item for items, _ in pending for item in items]
            try:
                results = await loop.run_in_executor(None, self._fn, batch)
                if len(results) != len(batch):
                    raise RuntimeError(f"served function returned {len(results)} results for {len(batch)} items")
            except Exception as e:  # noqa: BLE001 - every waiting caller gets the error
                for _, done in pending:
                    if not done.done():
                        done.set_exception(e)
                continue
            self.batches.append(len(batch))
            start = 0
            for items, done in pending:
                done.set_result(results[start : start + len(items)])
                start += len(items)

    def batch_sizes(self) -> list[int]:
        return list(self.batches)


class Served:
    """A handle on a batching service: ``served(items) -> results``, picklable to any Ray process."""

    def __init__(self, actor: Any) -> None:
        self._actor = actor

    def __call__(self, items: Sequence[Any]) -> list:
        return ray.get(self._actor.submit.remote(list(items)))

    def batch_sizes(self) -> list[int]:
        """The sizes of the batches served so far."""
        return ray.get(self._actor.batch_sizes.remote())


@contextlib.contextmanager
def serve(
    factory: Callable[[], Callable[[list], list]],
    *,
    num_gpus: float = 0.0,
    num_cpus: float = 0.0,
    max_batch: int = 64,
    max_wait_ms: float = 2.0,
) -> Iterator[Served]:
    """Start one batching actor for ``factory()`` (reserving ``num_gpus``, ``num_cpus``), yield its handle,
    and stop it on exit. ``max_wait_ms``: how long a batch waits for more requests once one arrived."""
    if max_batch < 1 or max_wait_ms < 0:
        raise ValueError(f"serve: max_batch={max_batch} must be >= 1 and max_wait_ms={max_wait_ms} >= 0")
    actor = _BatchServer.options(num_gpus=num_gpus, num_cpus=num_cpus, max_concurrency=1000).remote(
        factory, max_batch, max_wait_ms / 1e3
    )
    try:
        yield Served(actor)
    finally:
        ray.kill(actor, no_restart=True)
