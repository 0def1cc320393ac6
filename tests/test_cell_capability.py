"""Only the cell service moves the robot: a stranger's Ray driver that finds the hardware actor by name
is refused, and a local sweep's Ray listens on loopback only.

Real things: the session's local Ray hosting the pybullet cell (wrapped in a fault drill) in the
hardware actor, the real cell service over HTTP, a real MLflow server, and a separate Python process
that attaches to the same Ray with ``ray.init(address=...)`` as any other job of a cluster could.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest
import ray
from cellbook.cellclient import CellClient
from cellbook.cellconfig import CellServiceConfig
from cellbook.cellservice import CellService

from grasping.real.faults import CellFault
from grasping.types import Grasp, Observation
from tests.conftest import REPO_ROOT, worker_env

STUDY = REPO_ROOT / "experiments" / "real_eval.yaml"
GRASP = Grasp(row=32, col=32, angle_index=0, n_angles=16)
STRANGER_TIMEOUT_S = 180

# A stranger: any driver that can attach to the Ray cluster. It knows the actor's name (the default is
# documented) and tries every call that changes the robot, with no capability and with a guessed one.
STRANGER = r"""
import json, sys
import ray
ray.init(address=sys.argv[1], logging_level="ERROR", log_to_driver=False)
actor = ray.get_actor(sys.argv[2], namespace="ablations")
attempts = {
    "clear_fault(only_recoverable=False)": lambda: actor.clear_fault.remote(only_recoverable=False),
    "motion('home')": lambda: actor.motion.remote("home"),
    "motion('home') with a guessed capability": lambda: actor.motion.remote("home", capability=b"0" * 32),
    "stop()": lambda: actor.stop.remote(),
    "start()": lambda: actor.start.remote(),
    "__ray_call__ (run a closure on the actor)": lambda: actor.__ray_call__.remote(lambda host: host._cell.home()),
    "close()": lambda: actor.close.remote(),
}
out = {}
for what, call in attempts.items():
    try:
        ray.get(call(), timeout=60)
        out[what] = "obeyed"
    except Exception as e:  # the refusal crosses Ray wrapped in RayTaskError(<its class>)
        out[what] = f"{type(e).__name__}: {e}"
print("RESULT " + json.dumps(out))
"""


@pytest.fixture
def faulted_service(tmp_path, mlflow_server, ray_session):
    """A cell service whose cell latched an e-stop during the service's own pick (no motion counted)."""
    drill = {
        "factory": "tests.cell_rigs:sim_cell",
        "kwargs": {"seed": 3},
        "fault_at_picks": [0],
        "kind": "emergency_stop",
    }
    config = CellServiceConfig(
        book=tmp_path / "slots.sqlite",
        cell_factory="grasping.real.drill:FaultDrill",
        cell_kwargs=drill,
        studies=[STUDY],
        port=0,
        actor_name=f"cell-{uuid.uuid4().hex[:6]}",
        operators=["olga"],
        min_slot_s=1,
    )
    service = CellService(config, tracking_uri=mlflow_server, runs_root=tmp_path / "runs")
    service.start()
    try:
        with pytest.raises(CellFault, match="emergency_stop"):
            service.runner.cell.pick(GRASP)
        yield service, CellClient(service.url, user="olga")
    finally:
        service.stop()


def _python(script: str, *args: str, cwd: Path) -> dict:
    """Run ``script`` in a fresh Python process (no RAY_ADDRESS); the JSON it printed after ``RESULT``."""
    env = {k: v for k, v in worker_env().items() if k != "RAY_ADDRESS"}
    proc = subprocess.run(
        [sys.executable, "-c", script, *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=STRANGER_TIMEOUT_S,
        cwd=cwd,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"the script did not run:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1].removeprefix("RESULT "))


def _stranger(actor_name: str) -> dict[str, str]:
    return _python(STRANGER, ray.get_runtime_context().gcs_address, actor_name, cwd=REPO_ROOT)


def test_a_strangers_ray_driver_cannot_move_or_clear_the_cell(faulted_service):
    service, olga = faulted_service
    before = olga.status()["cell"]
    assert before["fault"]["kind"] == "emergency_stop" and before["motions"] == 0

    tried = _stranger(service.config.actor_name)

    for what, outcome in tried.items():
        assert "CellForbidden" in outcome and "obeys only the cell service" in outcome, f"{what}: {outcome}"
    assert "__ray_call__" in tried["__ray_call__ (run a closure on the actor)"]
    after = olga.status()["cell"]
    # nothing moved, the e-stop is still latched, the cell is still entered
    assert after["motions"] == 0 and after["fault"] == before["fault"], after
    assert after["started"] and after["cell"]["picks"] == before["cell"]["picks"]

    # the service itself still drives the cell: an operator clears the fault, a job's motions run
    assert olga.clear_fault()["cleared"]["kind"] == "emergency_stop"
    assert isinstance(service.runner.cell.observe(), Observation)
    service.runner.cell.home()
    service.runner.cell.stop()
    assert olga.status()["cell"]["motions"] == 2


def test_the_capability_is_not_readable_through_ray(faulted_service):
    service, _ = faulted_service
    capability = service.runner.cell._capability
    with pytest.raises(TypeError, match="stays in the cell service's process"):
        pickle.dumps(service.runner.cell)  # so it never travels as a Ray task's argument
    actor = ray.get_actor(service.config.actor_name, namespace="ablations")
    status = ray.get(actor.status.remote())
    seen = json.dumps(status, default=str) + repr(service.runner.cell) + service.config.actor_name
    assert capability.hex() not in seen and repr(capability) not in seen
    listed = [a for a in ray.util.list_named_actors(all_namespaces=True) if a["name"] == service.config.actor_name]
    assert listed and capability.hex() not in json.dumps(listed)


LOCAL_SWEEP_RAY = r"""
import json, os, sys
from pathlib import Path
import psutil, ray
from ablations.runtime import ray_runtime

@ray.remote
def where():
    return ray.get_runtime_context().get_node_id()

with ray_runtime(address=None, tracking_uri="http://127.0.0.1:9", project_root=Path(sys.argv[1])):
    ray.get(where.remote())  # a worker is up, listening too
    listening = []
    for proc in [psutil.Process(), *psutil.Process().children(recursive=True)]:
        try:
            conns = proc.net_connections(kind="inet")
        except psutil.Error:
            continue
        listening += [[proc.name(), c.laddr.ip, c.laddr.port] for c in conns if c.status == psutil.CONN_LISTEN]
    info = {"gcs": ray.get_runtime_context().gcs_address, "node_ip": ray.util.get_node_ip_address(),
            "nodes": [n["NodeManagerAddress"] for n in ray.nodes()], "listening": listening}
print("RESULT " + json.dumps(info))
"""

LOOPBACK_IPS = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}


def test_a_local_sweeps_ray_listens_on_loopback_only(tmp_path):
    info = _python(LOCAL_SWEEP_RAY, str(REPO_ROOT), cwd=tmp_path)
    assert info["gcs"].rsplit(":", 1)[0] in LOOPBACK_IPS and info["node_ip"] in LOOPBACK_IPS, info
    assert set(info["nodes"]) <= LOOPBACK_IPS, info
    names = {name for name, _, _ in info["listening"]}
    assert {"gcs_server", "raylet"} <= names, info  # the check saw Ray's own processes
    beyond = [entry for entry in info["listening"] if entry[1] not in LOOPBACK_IPS]
    assert not beyond, f"listening beyond loopback: {beyond}"


def _serve_command(tmp_path: Path, mlflow_server: str, *extra: str) -> tuple[list[str], dict[str, str], Path]:
    """``ablations cell serve`` on the pybullet cell with a Ray of its own: the command, its environment and
    the Ray temp dir (short: Ray's socket paths must fit 107 bytes), which the caller removes."""
    config = tmp_path / "cell.yaml"
    config.write_text(f"book: slots.sqlite\ncell_factory: tests.cell_rigs:sim_cell\nstudies: [{STUDY}]\nport: 0\n")
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
    env = {k: v for k, v in worker_env().items() if k != "RAY_ADDRESS"}
    env["RAY_TMPDIR"] = str(ray_tmp)
    argv = [str(Path(sys.executable).with_name("ablations")), "cell", "serve", "--config", str(config)]
    return [*argv, "--tracking-uri", mlflow_server, "--runs-dir", str(tmp_path / "runs"), *extra], env, ray_tmp


def test_cell_serve_starts_its_own_loopback_ray_and_the_service(tmp_path, mlflow_server):
    """``ablations cell serve`` without --address starts the robot's Ray through the same loopback start."""
    argv, env, ray_tmp = _serve_command(tmp_path, mlflow_server, "--once")
    try:
        done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=STRANGER_TIMEOUT_S)
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert done.returncode == 0 and "cell service on http://127.0.0.1:" in done.stdout, (done.stdout, done.stderr)


def test_cell_serve_stops_on_sigterm_as_on_ctrl_c(tmp_path, mlflow_server):
    """A service manager stops the service with SIGTERM: it ends as after Ctrl-C ("interrupted", exit 130,
    its Ray shut down), not through Ray's own handler (a stack dump, an abort, nothing closed)."""
    import psutil

    argv, env, ray_tmp = _serve_command(tmp_path, mlflow_server)
    out, err = tmp_path / "serve.out", tmp_path / "serve.err"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen(argv, stdout=stdout, stderr=stderr, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + STRANGER_TIMEOUT_S
        while "cell service on" not in out.read_text() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        assert proc.poll() is None, (out.read_text(), err.read_text())
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
        # Ray's processes of this service are gone too (ray.shutdown ran)
        while any(str(ray_tmp) in " ".join(_cmdline(p)) for p in psutil.process_iter()):
            assert time.monotonic() < deadline, "the service's Ray outlived it"
            time.sleep(0.5)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    said = err.read_text()
    assert code == 130 and "interrupted" in said and "SIGTERM received" not in said, (code, said)


def _cmdline(process) -> list[str]:  # psutil.Process
    try:
        return process.cmdline()
    except Exception:  # noqa: BLE001 - gone, or not ours to read
        return []
