"""``ctx.map_batches``: stream a Parquet dataset directory through a pool of workers with Ray Data.

A step hands over a callable class (built once per worker: a model loaded once, not per batch), the
constructor's keyword arguments and the dataset directory; the rows stream through the pool in batches and
the step gets back the batches the calls returned. The platform knows nothing of what the class does.

Two things matter on real clusters and small machines alike:

- The directory is a local copy on the trial's node (an artifact fetched there), so the trial reads its
  shards itself and puts them in Ray's object store, one block per shard; the workers that call the
  class may run anywhere, the blocks travel to them.
- The trial already holds its CPUs and only waits while the pool works, so the pool runs inside that
  reservation: no task of the dataset reserves a CPU of its own, and there are as many workers as the
  trial has CPUs. Anything that reserves one deadlocks a machine whose CPUs the trials hold (two trials
  on two cores, each waiting for a CPU for its pool): ``ray.data.read_parquet`` lists the files in a
  task that takes a CPU whatever ``num_cpus`` says, which is why the shards are not read through it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# Ray Data's console lines about choices the platform made for the user (progress bars off) and its
# end-of-run banner: the sweep's display says the same. Ray Data's own log file keeps them.
_PLATFORM_CHOSEN = ("Progress bars disabled.",)
_BANNER = " execution finished in "
_CHATTY_LOGGERS = ("ray.data._internal.progress", "ray.data._internal.execution.streaming_executor")


class _OffTheConsole(logging.Filter):
    """Marks Ray Data's banners ``hide``: its console handler drops such records, its file handler keeps them."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if message.startswith(_PLATFORM_CHOSEN) or (record.levelno <= logging.INFO and _BANNER in message):
            record.hide = True
        return True


def quiet_ray_data() -> None:
    """Keep Ray Data's banners off the trial's console (once per process; the filters live on its loggers)."""
    for name in _CHATTY_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, _OffTheConsole) for f in logger.filters):
            logger.addFilter(_OffTheConsole())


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
    quiet_ray_data()
    shards = sorted(path.glob("*.parquet"))
    if not shards:
        raise FileNotFoundError(f"map_batches: no .parquet shards in {path}")
    import pyarrow.parquet as pq

    ds = ray.data.from_arrow([pq.read_table(shard, columns=list(columns)) for shard in shards])
    out = ds.map_batches(
        fn_class,
        fn_constructor_kwargs=dict(fn_kwargs),
        batch_size=rows_per_batch,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=pool_size(num_workers, reserved_cpus=reserved_cpus)),
        num_cpus=0,
    )
    return [dict(batch) for batch in out.iter_batches(batch_size=None, batch_format="numpy")]
