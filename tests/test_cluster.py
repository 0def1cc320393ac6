"""A real two-node Ray cluster on this machine, driven through ``ablations sweep --address``.

Also: on a cluster a trial's checkpoint dir is mirrored to its run, so a retry whose node has no local
copy (here: the first attempt wipes it before dying) still resumes.

``ray start --head`` (1 CPU) plus a second ``ray start --address`` (1 CPU and the ``robot_cell``
resource), each with its own temporary dir and ports and a node marker in its environment. The nodes run
without the checkout on their PYTHONPATH, so the toy steps import only because the driver shipped the
checkout as the job's ``working_dir``. Both ``ray start --block`` processes lead their own process
groups, which teardown stops (never ``ray stop``, which would stop every Ray on the machine, the test
session's own included).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from ablations.readback import read_sweep
from ablations.server import free_port
from ablations.track import Tracker
from mlflow import MlflowClient

from tests.conftest import REPO_ROOT

RAY = str(Path(sys.executable).parent / "ray")
START_TIMEOUT_S = 120.0


def _node_env(marker: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    # Checkpoints are mirrored to the runs every 0.2 s here (30 s by default).
    env.update(RAY_USAGE_STATS_ENABLED="0", TOY_NODE_MARKER=marker, ABLATIONS_CHECKPOINT_SYNC_S="0.2")
    return env


def _start_node(args: list[str], *, marker: str, log: Path) -> subprocess.Popen:
    ports = [
        "--node-manager-port",
        "--object-manager-port",
        "--metrics-export-port",
        "--runtime-env-agent-port",
        "--dashboard-agent-grpc-port",
        "--dashboard-agent-listen-port",
    ]
    command = [RAY, "start", "--block", "--node-ip-address", "127.0.0.1", "--num-gpus", "0", "--disable-usage-stats"]
    for flag in ports:
        command += [flag, str(free_port())]
    with open(log, "wb") as out:
        return subprocess.Popen(
            [*command, *args],
            env=_node_env(marker),
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )


def _wait_started(proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while "Ray runtime started" not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{proc.args[:3]} did not come up; its log {log}:\n{log.read_text()[-3000:]}")
        time.sleep(0.1)


def _wait_listening(port: int) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
            return
        time.sleep(0.1)
    raise RuntimeError(f"the head's GCS never listened on 127.0.0.1:{port}")


def _stop(proc: subprocess.Popen, temp: Path) -> None:
    # SIGKILL, not `ray stop`: only this node's process group, and no graceful shutdown to wait for.
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    # Anything that left the group but still names this test's temp dir is this cluster's too.
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError, ValueError, ProcessLookupError):
            if str(temp).encode() in cmdline.read_bytes():
                os.kill(int(cmdline.parent.name), signal.SIGKILL)


@pytest.fixture(scope="module")
def two_nodes() -> Iterator[str]:
    # Short paths: Ray's unix sockets live under the temp dir and must fit in 107 characters.
    temp = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp"))
    port = free_port()
    procs: list[subprocess.Popen] = []
    try:
        head_log, cell_log = temp / "head.log", temp / "cell.log"
        procs.append(
            _start_node(
                [
                    "--head",
                    "--port",
                    str(port),
                    "--num-cpus",
                    "1",
                    "--include-dashboard",
                    "false",
                    "--ray-client-server-port",
                    str(free_port()),
                    "--temp-dir",
                    str(temp / "h"),
                ],
                marker="head",
                log=head_log,
            )
        )
        # The second node may start as soon as the head's GCS listens: both finish starting in parallel.
        _wait_listening(port)
        procs.append(
            _start_node(
                [
                    "--address",
                    f"127.0.0.1:{port}",
                    "--num-cpus",
                    "1",
                    "--resources",
                    json.dumps({"robot_cell": 1}),
                    "--temp-dir",
                    str(temp / "c"),
                ],
                marker="cell",
                log=cell_log,
            )
        )
        _wait_started(procs[0], head_log)
        _wait_started(procs[1], cell_log)
        yield f"127.0.0.1:{port}"
    finally:
        for proc in reversed(procs):
            _stop(proc, temp)
        shutil.rmtree(temp, ignore_errors=True)


def _sweep_on_cluster(study_file: Path, *, address: str, tracking_uri: str, runs: Path) -> subprocess.CompletedProcess:
    """``ablations sweep --address`` from the checkout, as a user runs it; it must succeed."""
    # The driver imports the steps to validate the study (as a user's checkout does); the nodes cannot.
    env = {**_node_env("driver"), "PYTHONPATH": str(REPO_ROOT)}
    command = [str(Path(sys.executable).parent / "ablations"), "sweep", str(study_file), "--address", address]
    command += ["--tracking-uri", tracking_uri, "--runs-dir", str(runs)]
    done = subprocess.run(command, env=env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


STUDY = """\
name: {name}
stages:
  on_cell:
    step: tests.toy_steps:where
    params: {{salt: {salt}}}
    grid: {{i: [0, 1, 2]}}
    resources: {{cpus: 0.5, custom: {{robot_cell: 1}}}}
  anywhere:
    step: tests.toy_steps:where
    params: {{salt: {salt}-any}}
    grid: {{i: [0, 1]}}
    resources: {{cpus: 0.5}}
  resume:
    step: tests.toy_steps:resume_elsewhere
    params: {{salt: {salt}}}
    retries: 1
    resources: {{cpus: 0.5}}
"""


def test_a_robot_cell_stage_runs_only_on_the_node_that_has_the_cell(
    two_nodes: str, tmp_path: Path, mlflow_server: str
) -> None:
    salt = uuid.uuid4().hex[:8]
    name = f"toy-cluster-{salt}"
    study_file = tmp_path / "cluster.yaml"
    study_file.write_text(STUDY.format(name=name, salt=salt))
    done = _sweep_on_cluster(study_file, address=two_nodes, tracking_uri=mlflow_server, runs=tmp_path / "runs")
    assert "ran 6, failed 0" in done.stdout

    _, records = read_sweep(Tracker(mlflow_server), name)
    results = {r.name: r.result for r in records}
    on_cell = [v for k, v in results.items() if k.startswith("on_cell[")]
    assert len(on_cell) == 3
    assert {r["marker"] for r in on_cell} == {"cell"} and all(r["node_has_robot_cell"] for r in on_cell)
    assert len({r["node_id"] for r in on_cell}) == 1
    anywhere = [v for k, v in results.items() if k.startswith("anywhere[")]
    assert len(anywhere) == 2 and {r["marker"] for r in anywhere} <= {"head", "cell"}
    # The code came with the job: imported from Ray's copy of the checkout, not from the checkout itself.
    for r in on_cell + anywhere:
        assert "runtime_resources" in r["toy_steps_file"] and not r["toy_steps_file"].startswith(str(REPO_ROOT))
        # and so did every package of platform/, not an older copy installed on the nodes
        for package, file in r["platform_files"].items():
            assert "runtime_resources" in file and not file.startswith(str(REPO_ROOT)), (package, file)
        assert "working_dir_files" in r["cwd"]
    client = MlflowClient(mlflow_server)
    assert {client.get_run(r.run_id).info.status for r in records} == {"FINISHED"}
    # The retry found the checkpoint its first attempt wrote, though that attempt wiped its local copy.
    resumed = results["resume[seed=0]"]
    assert resumed["resumed_with"]["epoch"] == 3 and resumed["resumed_with"]["pid"] != resumed["pid"]


BANK_STUDY = """\
name: {name}
scale: smoke
stages:
  bank:
    step: grasping.studies:bank_states
    params: {{n_states: 12, stride: 2}}
    # two pool actors of one CPU each: one on each node (the trial lends its own while it waits)
    resources: {{cpus: 0.5, actors: 2}}
"""


def test_simulation_shards_run_on_both_nodes_and_give_the_same_bank(
    two_nodes: str, tmp_path: Path, mlflow_server: str
) -> None:
    import numpy as np

    from grasping.sim import SimConfig
    from grasping.sim.bank import collect_episode, number_states, read_bank

    name = f"bank-cluster-{uuid.uuid4().hex[:8]}"
    study_file = tmp_path / "bank.yaml"
    study_file.write_text(BANK_STUDY.format(name=name))
    _sweep_on_cluster(study_file, address=two_nodes, tracking_uri=mlflow_server, runs=tmp_path / "runs")
    (rec,) = read_sweep(Tracker(mlflow_server), name)[1]
    client = MlflowClient(mlflow_server)
    metrics = client.get_run(rec.run_id).data.metrics
    assert metrics["pool_workers"] == 2 and metrics["pool_nodes"] == 2  # shards ran on both nodes
    bank = read_bank(Path(client.download_artifacts(rec.run_id, "bank.parquet", str(tmp_path))))
    # the bank a single process builds from the same seed: the same states, whatever ran them where
    seed = int(np.random.SeedSequence([0, 60]).generate_state(1)[0] % 2**31)
    episodes, have = [], 0
    while have < 12:
        episodes.append(collect_episode(config=SimConfig.preset("smoke"), seed=seed, episode=len(episodes), stride=2))
        have += len(episodes[-1])
    assert bank.states == tuple(number_states(episodes, 12))
