"""Checkpoint mirroring to a run, through the real MLflow server: push on change, restore when empty."""

from __future__ import annotations

import time
from pathlib import Path

from ablations.checkpoints import CheckpointSync
from mlflow import MlflowClient


def _run(client: MlflowClient) -> str:
    exp = client.create_experiment(f"ckpt-{time.time_ns()}")
    return client.create_run(exp).info.run_id


def test_push_uploads_only_changes_and_restore_fills_an_empty_dir(tmp_path: Path, mlflow_server: str) -> None:
    client = MlflowClient(mlflow_server)
    run_id = _run(client)
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    sync = CheckpointSync(client=client, run_id=run_id, directory=here, interval_s=60)
    assert sync.push() is False  # nothing to upload yet
    (here / "sub").mkdir()
    (here / "sub" / "model.bin").write_bytes(b"\x00\x01" * 100)
    (here / "state.json").write_text('{"epoch": 1}')
    assert sync.push() is True and sync.push() is False
    (here / "state.json").write_text('{"epoch": 2}')
    assert sync.push() is True

    other = CheckpointSync(client=client, run_id=run_id, directory=there, interval_s=60)
    assert other.restore() == 2
    assert (there / "state.json").read_text() == '{"epoch": 2}'
    assert (there / "sub" / "model.bin").read_bytes() == b"\x00\x01" * 100
    assert other.restore() == 0  # a local copy is never overwritten
    assert other.push() is False  # what was restored is what the run has


def test_the_background_thread_mirrors_new_files(tmp_path: Path, mlflow_server: str) -> None:
    client = MlflowClient(mlflow_server)
    run_id = _run(client)
    sync = CheckpointSync(client=client, run_id=run_id, directory=tmp_path, interval_s=0.05)
    sync.start()
    try:
        (tmp_path / "last.json").write_text("{}")
        deadline = time.monotonic() + 60
        while not client.list_artifacts(run_id, "checkpoint") and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sync.stop()
    assert [f.path for f in client.list_artifacts(run_id, "checkpoint")] == ["checkpoint/last.json"]
