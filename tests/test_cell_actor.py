"""The hardware actor on a real local Ray, hosting the real pybullet cell (wrapped in a fault drill).

A pick is held open by a gate file so that status queries are asked while a motion truly runs.
"""

import json
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import pytest
import ray
from cellbook.cell import (
    CellBusy,
    CellFaulted,
    CellForbidden,
    CellHost,
    CellUnavailable,
    capability_digest,
    new_capability,
)
from cellbook.remotecell import start_cell_actor, stop_cell_actor

from grasping.real.calibration import CalibrationError
from grasping.real.cell import RealCell
from grasping.real.faults import CellFault, FaultKind
from grasping.types import Grasp, Observation, PickOutcome

GRASP = Grasp(row=32, col=32, angle_index=0, n_angles=16)


def _wait_for(path, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.02)


@pytest.fixture
def gated(ray_session, tmp_path):
    gate = tmp_path / "gate"
    gate.mkdir()
    kwargs = {
        "gate_dir": str(gate),
        "factory": "tests.cell_rigs:sim_cell",
        "kwargs": {"seed": 1},
        "fault_at_picks": [1],
        "kind": "protective_stop",
    }
    cell = start_cell_actor(factory="tests.cell_rigs:GatedCell", kwargs=kwargs, name=f"cell-{uuid.uuid4().hex[:6]}")
    yield cell, gate
    stop_cell_actor(cell)


def test_status_is_answered_while_a_motion_runs_and_a_second_motion_is_refused(gated):
    cell, gate = gated
    assert ray.available_resources().get("robot_cell", 0) == 0, "the actor must hold the robot_cell resource"
    (gate / "hold").write_text("1")
    running = ThreadPoolExecutor(max_workers=1).submit(cell.pick, GRASP)
    _wait_for(gate / "entered")
    status = cell.status()
    assert status["busy"]["motion"] == "pick" and status["motions"] == 0
    with pytest.raises(CellBusy, match="busy with pick; one motion at a time"):
        cell.observe()
    (gate / "hold").unlink()
    outcome = running.result(timeout=120)
    assert isinstance(outcome, PickOutcome) and outcome.grasp == GRASP
    status = cell.status()
    assert status["busy"] is None and status["motions"] == 1 and status["cell"]["picks"] == 1
    assert isinstance(cell.observe(), Observation) and cell.workspace.size_px == 64


def test_a_fault_reaches_the_caller_as_itself_is_latched_and_never_retried(gated):
    cell, _ = gated
    cell.pick(GRASP)
    with pytest.raises(CellFault, match="protective_stop: drill") as info:
        cell.pick(GRASP)
    assert info.value.kind is FaultKind.PROTECTIVE_STOP and info.value.recoverable
    status = cell.status()
    assert status["fault"]["kind"] == "protective_stop" and status["fault"]["motion"] == "pick"
    # the faulted pick was attempted once: no automatic retry by the actor or by Ray
    assert status["cell"]["drill"]["pick_calls"] == 2 and status["cell"]["picks"] == 1 and status["motions"] == 1
    assert cell.clear_fault()["kind"] == "protective_stop" and cell.status()["fault"] is None
    cell.pick(GRASP)
    assert cell.status()["cell"]["picks"] == 2


def test_a_lost_actor_is_reported_as_unavailable(gated):
    cell, _ = gated
    cell.status()
    ray.kill(cell.actor, no_restart=True)
    with pytest.raises(CellUnavailable, match="hardware actor is gone"):
        cell.pick(GRASP)


def test_one_actor_per_name(gated, ray_session):
    cell, _ = gated
    name = ray.get(cell.actor.status.remote())["factory"]
    assert name == "tests.cell_rigs:GatedCell"
    existing = [a for a in ray.util.list_named_actors(all_namespaces=True) if a["name"].startswith("cell-")]
    with pytest.raises(RuntimeError, match="already runs"):
        start_cell_actor(factory="tests.cell_rigs:sim_cell", name=existing[0]["name"])


def test_a_non_recoverable_fault_blocks_motions_until_an_operator_clears_it(tmp_path):
    cap = new_capability()
    host = CellHost(
        factory="grasping.real.drill:FaultDrill",
        verifier=capability_digest(cap),
        kwargs={"factory": "tests.cell_rigs:sim_cell", "fault_at_picks": [0], "kind": "emergency_stop"},
    )
    host.start(capability=cap)
    try:
        with pytest.raises(CellFault, match="emergency_stop"):
            host.motion("pick", GRASP, capability=cap)
        with pytest.raises(CellFaulted, match="latched a emergency_stop fault"):
            host.motion("observe", capability=cap)
        assert host.clear_fault(only_recoverable=True, capability=cap) is None  # the next job may not clear it
        with pytest.raises(CellForbidden, match=r"clear_fault\(only_recoverable=False\) refused.*a wrong capability"):
            host.clear_fault(only_recoverable=False, capability=new_capability())
        assert host.clear_fault(only_recoverable=False, capability=cap)["kind"] == "emergency_stop"
        assert isinstance(host.motion("observe", capability=cap), Observation)
        with pytest.raises(ValueError, match="unknown motion 'stop_all'"):
            host.motion("stop_all", capability=cap)
    finally:
        host.close(capability=cap)


def test_a_corrupt_calibration_is_refused_when_the_actor_starts(ray_session, tmp_path):
    (tmp_path / "calibration.json").write_text(
        json.dumps({"format": "grasping-student/camera-calibration", "version": 1, "cam_to_base": [[1, 0, 0]]})
    )
    config = tmp_path / "real_cell.json"
    config.write_text(json.dumps({"image_px": 64, "calibration_path": "calibration.json", "robot_host": "192.0.2.1"}))
    # in process: the cell's constructor already refuses it, before __enter__ would connect or move
    with pytest.raises(CalibrationError, match=r"calibration.json: field 'cam_to_base': must be a 4x4 list"):
        RealCell.from_file(str(config))
    name = f"cell-{uuid.uuid4().hex[:6]}"
    with pytest.raises(CalibrationError, match=r"calibration.json: field 'cam_to_base'"):
        start_cell_actor(factory="grasping.real.cell:RealCell.from_file", kwargs={"path": str(config)}, name=name)
    assert name not in {a["name"] for a in ray.util.list_named_actors(all_namespaces=True)}
