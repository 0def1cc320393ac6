"""``ctx.map_batches`` on real Ray Data: a slow batch is not a stalled dataset."""

from __future__ import annotations

import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import ray
from ablations.batches import map_batches


class SlowDouble:
    """Sleeps longer than the stall guard the test sets before answering its one batch."""

    def __init__(self, *, pause_s: float) -> None:
        self.pause_s = pause_s

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        time.sleep(self.pause_s)
        return {"x": batch["x"], "twice": batch["x"] * 2}


def test_a_batch_slower_than_ray_datas_stall_guard_still_finishes(ray_session, tmp_path):
    pq.write_table(pa.table({"x": np.arange(8, dtype=np.int64)}), tmp_path / "part-0.parquet")
    context = ray.data.DataContext.get_current()
    before = context.execution_no_progress_timeout_s
    context.execution_no_progress_timeout_s = 1  # what a loaded machine looks like to the guard, sooner
    try:
        out = map_batches(SlowDouble, dataset=tmp_path, fn_kwargs={"pause_s": 6.0}, columns=["x"], reserved_cpus=1,
                          rows_per_batch=8)  # fmt: skip
    finally:
        context.execution_no_progress_timeout_s = before
    twice = np.concatenate([b["twice"] for b in out])
    assert sorted(twice.tolist()) == [2 * i for i in range(8)]
