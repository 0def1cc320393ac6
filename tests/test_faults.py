"""Faults with the real parts: SIGKILL of a worker mid-trial, SIGKILL of the sweep driver, dead addresses.

Synchronisation is by files: a trial writes its pid where the test waits for it, and parks on a file the
test writes (or never writes), so no test depends on how fast this machine is.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.server import free_port
from ablations.spec import load_study
from ablations.sweep import run_sweep
from mlflow import MlflowClient
from rich.console import Console

from tests.toy_steps import wait_for

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")

CHECKPOINTED = """\
name: {name}
seeds: [0, 1]
stages:
  train:
    step: tests.toy_steps:checkpointed
    params: {{epochs: 4, hold_at: 2, signal_dir: "{sig}", salt: {salt}}}
    retries: 2
"""


def _children(client: MlflowClient, parent_id: str) -> list:
    exp = client.get_run(parent_id).info.experiment_id
    return client.search_runs([exp], filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'", max_results=100)


def test_sigkill_of_a_worker_retries_and_resumes_from_the_checkpoint(tmp_path: Path, mlflow_server: str) -> None:
    salt = uuid.uuid4().hex[:8]
    sig = tmp_path / "signals"
    sig.mkdir()
    study_file = tmp_path / "ckpt.yaml"
    study_file.write_text(CHECKPOINTED.format(name=f"toy-kill-worker-{salt}", sig=sig, salt=salt))
    killed: list[int] = []

    def kill_workers() -> None:
        for seed in (0, 1):
            pid_file = sig / f"{salt}-{seed}.pid"
            wait_for(pid_file, timeout_s=180)
            killed.append(int(pid_file.read_text()))
            os.kill(killed[-1], signal.SIGKILL)

    killer = threading.Thread(target=kill_workers, daemon=True)
    killer.start()
    out = run_sweep(
        load_study(study_file), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160)
    )
    killer.join(timeout=10)
    assert len(killed) == 2 and out.exit_code == 0 and out.ran == 2
    client = MlflowClient(mlflow_server)
    for rec in out.records:
        # Second attempt, resumed after the two epochs the first one checkpointed.
        assert rec.result == {"epochs": 4, "attempts": 2, "resumed_from": 2}
        assert client.get_run(rec.run_id).info.status == "FINISHED"
        assert [m.step for m in client.get_metric_history(rec.run_id, "epoch_loss")] == [0, 1, 2, 3]
    assert sorted((sig / "completions.txt").read_text().split()) == [f"{salt}-0", f"{salt}-1"]
    assert len(_children(client, out.parent_run_id)) == 2  # one run per trial, retries included


GATED = """\
name: {name}
stages:
  work:
    step: tests.toy_steps:gated
    params: {{signal_dir: "{sig}", hold: 2, salt: {salt}}}
    grid: {{i: [0, 1, 2, 3]}}
    max_concurrent: 1
"""


def _gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_sigkill_of_the_driver_then_the_same_command_finishes_only_what_is_missing(
    tmp_path: Path, mlflow_server: str, subprocess_env: dict[str, str]
) -> None:
    salt = uuid.uuid4().hex[:8]
    name = f"toy-kill-driver-{salt}"
    sig = tmp_path / "signals"
    sig.mkdir()
    study_file = tmp_path / "gated.yaml"
    study_file.write_text(GATED.format(name=name, sig=sig, salt=salt))
    ablations = str(Path(sys.executable).parent / "ablations")
    command = [
        ablations,
        "sweep",
        str(study_file),
        "--tracking-uri",
        mlflow_server,
        "--runs-dir",
        str(tmp_path / "runs"),
    ]
    with open(tmp_path / "first.log", "wb") as log:
        driver = subprocess.Popen(
            command, env=subprocess_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 240
        while not (sig / "started-2").exists():
            # A driver that stopped on its own (an error) would leave us waiting: say why instead.
            assert driver.poll() is None, (tmp_path / "first.log").read_text()
            assert time.monotonic() < deadline, "trial 2 never started"
            time.sleep(0.05)
        parked = int((sig / "started-2").read_text())
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=30)
        # The driver's local Ray shares its fate: the parked trial's worker goes with it.
        assert _gone(parked, timeout_s=60), "the killed driver's trial kept running"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGKILL)
    assert sorted((sig / "completions.txt").read_text().split()) == ["0", "1"]

    (sig / "go").write_text("")
    again = subprocess.run(command, env=subprocess_env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "1 left running by a stopped driver will rerun" in again.stdout
    assert "reused 2 finished trials, ran 2, failed 0" in again.stdout
    # Every trial completed exactly once over both commands.
    assert sorted((sig / "completions.txt").read_text().split()) == ["0", "1", "2", "3"]

    client = MlflowClient(mlflow_server)
    exp = client.get_experiment_by_name(name).experiment_id
    runs = client.search_runs([exp], max_results=100)
    assert all(r.info.status != "RUNNING" for r in runs), [(r.info.run_name, r.info.status) for r in runs]
    trials = [r for r in runs if r.data.tags.get("ablations.role") == "trial"]
    finished = [r.info.run_name for r in trials if r.info.status == "FINISHED"]
    assert sorted(finished) == [f"work[i={i},seed=0]" for i in range(4)]  # one FINISHED run per trial
    (stale,) = [r for r in trials if r.info.status == "KILLED"]
    assert stale.info.run_name == "work[i=2,seed=0]" and "left RUNNING" in stale.data.tags["ablations.error"]
    for r in trials:
        assert r.data.tags["ablations.sweep"] == name and r.data.tags["ablations.stage"] == "work"
        assert r.data.tags["ablations.trial_key"] and r.data.tags["ablations.scale"] == "smoke"
        assert "ablations.git_commit" in r.data.tags


ONE_STAGE = """\
name: {name}
stages:
  side:
    step: tests.toy_steps:summarize
    params: {{salt: {salt}}}
"""


def test_unreachable_tracking_server_or_ray_address_is_reported_before_anything_starts(
    tmp_path: Path, mlflow_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    salt = uuid.uuid4().hex[:8]
    name = f"toy-unreachable-{salt}"
    study_file = tmp_path / "one.yaml"
    study_file.write_text(ONE_STAGE.format(name=name, salt=salt))
    dead = f"127.0.0.1:{free_port()}"

    capsys.readouterr()
    assert main(["sweep", str(study_file), "--tracking-uri", f"http://{dead}"]) == 1
    err = capsys.readouterr().err
    assert f"tracking server http://{dead} is unreachable: tried GET http://{dead}/health" in err
    assert "Connection refused" in err

    assert main(["sweep", str(study_file), "--tracking-uri", mlflow_server, "--address", dead]) == 1
    err = capsys.readouterr().err
    assert f"Ray cluster {dead} is unreachable: tried a TCP connection to {dead}" in err
    assert "no trial was started" in err
    assert MlflowClient(mlflow_server).get_experiment_by_name(name) is None  # not even the sweep's run


NEEDY = """\
name: toy-needy
stages:
  fits:
    step: tests.toy_steps:summarize
  gpu:
    step: tests.toy_steps:summarize
    params: {salt: gpu}
    resources: {gpus: 1}
  arm2:
    step: tests.toy_steps:summarize
    params: {salt: arm2}
    resources: {cpus: 0.5, custom: {second_arm: 1}}
"""


def test_stages_that_no_node_can_host_are_named_with_what_they_need(tmp_path: Path) -> None:
    from ablations.sweep import infeasible_stages

    study_file = tmp_path / "needy.yaml"
    study_file.write_text(NEEDY)
    problems = infeasible_stages(load_study(study_file), ["fits", "gpu", "arm2"])
    assert len(problems) == 2
    assert problems[0].startswith("stage 'gpu' (per trial) needs {'CPU': 1.0, 'GPU': 1.0}; no Ray node has that")
    assert problems[1].startswith("stage 'arm2' (per trial) needs {'CPU': 0.5, 'second_arm': 1.0}")
