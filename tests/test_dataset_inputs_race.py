"""Trials that log the same Parquet dataset at the same moment all get it as an input: MLflow's store looks
a dataset up and then inserts it, so concurrent first logs race on its unique constraint (seen in a study:
the students of one top-n sweep, started together, lost their dataset inputs to ``UNIQUE constraint
failed``)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from ablations.datasets import INPUT, log_parquet_input
from mlflow import MlflowClient

WRITERS = 8


def test_concurrent_first_logs_of_one_dataset_all_land(tmp_path: Path) -> None:
    data = tmp_path / "dataset"
    data.mkdir()
    pq.write_table(pa.table({"x": np.arange(10)}), data / "part-0.parquet")
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.create_experiment("race", artifact_location=str(tmp_path / "artifacts"))
    runs = [client.create_run(experiment).info.run_id for _ in range(WRITERS)]
    start, errors = threading.Barrier(WRITERS), []

    def log(run_id: str) -> None:
        start.wait()
        try:
            log_parquet_input(
                client, run_id=run_id, local_path=data, source_run_id=runs[0], artifact_path="dataset", context=INPUT
            )
        except Exception as e:  # noqa: BLE001 - the test reports every writer's failure
            errors.append(repr(e)[:200])

    threads = [threading.Thread(target=log, args=(run_id,)) for run_id in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for run_id in runs:
        (got,) = client.get_run(run_id).inputs.dataset_inputs
        assert got.dataset.name == "dataset" and got.tags[0].value == INPUT
