"""``--force STAGE`` really recomputes: its trials start from empty checkpoint dirs in new runs, while a
forced trial whose worker is lost still resumes from the checkpoint of its own run (real Ray, real MLflow).

Before the fix a forced trial found the old run's last checkpoint in ``checkpoints/<key>`` and "trained"
nothing: the old model came back under a new run.
"""

from __future__ import annotations

import os
import signal
import threading
import uuid
from pathlib import Path

import pytest
from ablations.spec import load_study
from ablations.sweep import SweepOutcome, run_sweep
from ablations.trialtask import claim_checkpoint_dir
from mlflow import MlflowClient
from rich.console import Console

from tests.toy_steps import wait_for

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")

STUDY = """\
name: {name}
stages:
  teacher:
    step: tests.toy_steps:checkpointed
    params: {{epochs: 4, hold_at: 2, signal_dir: "{sig}", salt: {salt}}}
    retries: 1
"""


def _sweep_killing_the_first_attempt(
    study_file: Path, *, runs: Path, sig: Path, salt: str, force: list[str]
) -> SweepOutcome:
    """One sweep; its trial's first attempt parks after two epochs (``hold_at``) and is SIGKILLed."""
    pid_file = sig / f"{salt}-0.pid"
    pid_file.unlink(missing_ok=True)  # the previous sweep's
    killed: list[int] = []

    def kill() -> None:
        wait_for(pid_file, timeout_s=180)
        killed.append(int(pid_file.read_text()))
        os.kill(killed[-1], signal.SIGKILL)

    killer = threading.Thread(target=kill, daemon=True)
    killer.start()
    out = run_sweep(
        load_study(study_file),
        tracking_uri=os.environ["MLFLOW_TRACKING_URI"],
        runs_root=runs,
        force=force,
        console=Console(width=160),
    )
    killer.join(timeout=10)
    assert len(killed) == 1, "the first attempt never parked: it did not train from epoch 0"
    return out


def test_a_forced_trial_retrains_from_scratch_and_its_retry_resumes(tmp_path: Path, mlflow_server: str) -> None:
    salt = uuid.uuid4().hex[:8]
    sig, runs = tmp_path / "signals", tmp_path / "runs"
    sig.mkdir()
    study_file = tmp_path / "force.yaml"
    study_file.write_text(STUDY.format(name=f"toy-force-{salt}", sig=sig, salt=salt))
    client = MlflowClient(mlflow_server)

    fresh = _sweep_killing_the_first_attempt(study_file, runs=runs, sig=sig, salt=salt, force=[])
    forced = _sweep_killing_the_first_attempt(study_file, runs=runs, sig=sig, salt=salt, force=["teacher"])
    assert fresh.exit_code == forced.exit_code == 0 and fresh.ran == forced.ran == 1
    (before,), (after,) = fresh.records, forced.records
    assert after.run_id != before.run_id and after.key == before.key  # a new run of the same trial
    # The same training both times: four epochs from zero, killed after two, the retry resumed at two.
    assert before.result == after.result == {"epochs": 4, "attempts": 2, "resumed_from": 2}
    for rec in (before, after):
        assert [m.step for m in client.get_metric_history(rec.run_id, "epoch_loss")] == [0, 1, 2, 3]
        assert client.get_run(rec.run_id).info.status == "FINISHED"
    assert (runs / "checkpoints" / f"{after.key}.run").read_text() == after.run_id
    # Each sweep completed its trial once (the killed attempts never got there).
    assert (sig / "completions.txt").read_text().split() == [f"{salt}-0", f"{salt}-0"]


def test_only_a_new_run_empties_the_checkpoint_dir(tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints" / "k1"
    ckpt.mkdir(parents=True)
    (ckpt / "last.pt").write_text("old model")
    assert claim_checkpoint_dir(directory=ckpt, run_id="run-a") is True
    assert ckpt.is_dir() and not any(ckpt.iterdir())
    (ckpt / "last.pt").write_text("run-a, epoch 2")
    assert claim_checkpoint_dir(directory=ckpt, run_id="run-a") is False  # a retry of run-a resumes
    assert (ckpt / "last.pt").read_text() == "run-a, epoch 2"
    assert claim_checkpoint_dir(directory=ckpt, run_id="run-b") is True  # forced again: a new run
    assert not any(ckpt.iterdir())
