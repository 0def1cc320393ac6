"""``ctx.map_batches`` on real Ray Data, from inside a trial that holds every CPU of the cluster (as two
trials on a 2-core machine do): the pool must run inside that reservation, or the dataset never starts."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import ray
from ablations.batches import map_batches


class Double:
    def __init__(self, *, offset: int) -> None:
        self.offset = offset

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"x": batch["x"], "twice": batch["x"] * 2 + self.offset}


def _trial(folder: str, cpus: float) -> list[int]:
    out = map_batches(
        Double, dataset=folder, fn_kwargs={"offset": 1}, columns=["x"], reserved_cpus=cpus, rows_per_batch=4
    )
    return sorted(int(v) for b in out for v in b["twice"])


def test_a_trial_holding_every_cpu_still_gets_its_batches(ray_session, tmp_path):
    for i in range(3):  # three shards, as the dataset writer leaves them
        pq.write_table(pa.table({"x": np.arange(5 * i, 5 * i + 5, dtype=np.int64)}), tmp_path / f"part-{i:05d}.parquet")
    (tmp_path / "_dataset.json").write_text("{}")  # metadata beside the shards is not a shard
    cpus = ray.cluster_resources()["CPU"]
    trial = ray.remote(num_cpus=cpus)(_trial)
    # Before the shards were read in the trial, Ray Data's file listing waited for a free CPU forever.
    assert ray.get(trial.remote(str(tmp_path), cpus), timeout=180) == [2 * v + 1 for v in range(15)]


def test_a_folder_without_shards_is_named(ray_session, tmp_path):
    with pytest.raises(FileNotFoundError, match=f"no .parquet shards in {tmp_path}"):
        map_batches(Double, dataset=tmp_path, fn_kwargs={"offset": 0}, columns=["x"], reserved_cpus=1)
