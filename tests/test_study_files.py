"""A study that says nothing about retries (issue 18, item 7): its lost workers are retried, while an
exception its step raises fails the trial at once.
"""

from __future__ import annotations

import os
import signal
import threading
import uuid
from pathlib import Path

import pytest
from rich.console import Console

from ablations.spec import DEFAULT_RETRIES, load_study
from ablations.sweep import run_sweep
from ablations.track import FAILED, FINISHED
from tests.toy_steps import wait_for


DEFAULT_RETRY = """\
name: {name}
stages:
  train:
    step: tests.toy_steps:checkpointed
    params: {{epochs: 4, hold_at: 2, signal_dir: "{sig}", salt: {salt}}}
  raises:
    step: tests.toy_steps:flaky_raise
    params: {{salt: {salt}}}
"""


@pytest.mark.usefixtures("ray_session")
def test_a_default_study_retries_a_lost_worker_but_not_an_exception(tmp_path: Path, mlflow_server: str) -> None:
    salt, sig, path = uuid.uuid4().hex[:8], tmp_path / "signals", tmp_path / "default.yaml"
    sig.mkdir()
    path.write_text(DEFAULT_RETRY.format(name=f"toy-default-retries-{salt}", sig=sig, salt=salt))
    study = load_study(path)  # no retries, no retry_exceptions: the defaults
    pid_file, killed = sig / f"{salt}-0.pid", threading.Event()

    def kill_the_worker() -> None:  # from a thread: run_sweep blocks this one until the sweep ends
        wait_for(pid_file, timeout_s=180)
        os.kill(int(pid_file.read_text()), signal.SIGKILL)
        killed.set()

    threading.Thread(target=kill_the_worker, daemon=True).start()
    out = run_sweep(study, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160))
    by_stage = {r.stage: r for r in out.records}
    assert killed.wait(timeout=10) and out.exit_code == 1
    # The killed worker's trial ran again and resumed from its checkpoint; it is counted once.
    assert by_stage["train"].status == FINISHED, by_stage["train"].error
    assert by_stage["train"].result == {"epochs": 4, "attempts": 2, "resumed_from": 2}
    assert (sig / "completions.txt").read_text().split() == [f"{salt}-0"]
    # The step's own exception is not the cluster's fault: one attempt, the trial fails with it.
    assert by_stage["raises"].status == FAILED and "first attempt fails on purpose" in (by_stage["raises"].error or "")
    assert {s.retries for s in study.stages.values()} == {DEFAULT_RETRIES} and DEFAULT_RETRIES >= 1
