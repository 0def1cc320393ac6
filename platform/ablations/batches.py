"""``ctx.map_batches``: stream a Parquet dataset directory through a pool of workers with Ray Data.

A step hands over a callable class (built once per worker: a model loaded once, not per batch), the
constructor's keyword arguments and the dataset directory; the rows stream through the pool in batches and
the step gets back the batches the calls returned. The platform knows nothing of what the class does.

Two things matter on real clusters and small machines alike:

- The directory is a local copy on the trial's node (an artifact fetched there), so the read tasks are
  pinned to that node; the workers that call the class may run anywhere, the blocks travel through Ray's
  object store.
- The trial already holds its CPUs and only waits while the pool works, so the pool runs inside that
  reservation: its read tasks and workers reserve no CPUs of their own, and there are as many workers as
  the trial has CPUs. Reserving more would deadlock a small machine whose CPUs the trials hold (two
  trials on two cores, each waiting for a CPU for its pool).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def pool_size(requested: int | None, *, reserved_cpus: float) -> int:
    """Workers to start: ``requested`` or one per CPU of the trial's reservation, at least one."""
    return max(1, requested or math.floor(reserved_cpus))


def map_batches(
    fn_class: type,
    *,
    dataset: Path,
    fn_kwargs: Mapping[str, Any],
    columns: list[str],
    reserved_cpus: float,
    rows_per_batch: int = 64,
    num_workers: int | None = None,
) -> list[dict[str, Any]]:
    """Run ``fn_class(**fn_kwargs)`` over the rows of ``dataset`` on Ray Data; the returned batches."""
    import ray

    path = Path(dataset)
    if not path.is_dir():
        raise FileNotFoundError(f"map_batches: {path} is not a dataset directory")
    # The sweep's own display shows the trial running; Ray Data's bars would flood the driver's terminal.
    context = ray.data.DataContext.get_current()
    context.enable_progress_bars = False
    context.print_on_execution_start = False
    # Ray Data fails a dataset that yields no output for a while (10 min by default). A batch on a loaded
    # 2-core machine, or in a low-priority sweep, can legitimately take that long; a dead worker still
    # fails the trial, which the platform retries, so the stall guard only kills healthy work here.
    if hasattr(context, "execution_no_progress_timeout_s"):
        context.execution_no_progress_timeout_s = -1
    # Every Ray node carries its id as the label ray.io/node-id: the reads go to this one.
    here = {"ray.io/node-id": ray.get_runtime_context().get_node_id()}
    ds = ray.data.read_parquet(str(path), columns=list(columns), num_cpus=0, label_selector=here)
    out = ds.map_batches(
        fn_class,
        fn_constructor_kwargs=dict(fn_kwargs),
        batch_size=rows_per_batch,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=pool_size(num_workers, reserved_cpus=reserved_cpus)),
        num_cpus=0,
    )
    return [dict(batch) for batch in out.iter_batches(batch_size=None, batch_format="numpy")]
