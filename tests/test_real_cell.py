"""``RealCell`` end to end with stand-ins only where the hardware would be.

Arm: ``RecordingRTDE`` in place of the ur-rtde interfaces. Gripper: the real ``Robotiq2F85`` client
talking to ``URCapServer`` over a socket. Camera: a synthetic D415 that renders boxes through a pinhole
model. Everything else (limits, calibration loading, heightmap, pick sequence, reset) is the real code.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from grasping.cell import Cell
from grasping.geometry import AngleGrid, gripper_yaw
from grasping.real.arm import MotionRefused, UR5eArm, tool_tilt
from grasping.real.calibration import Calibration, CalibrationError, save_calibration
from grasping.real.camera import CameraConfig, D415Camera, Frame
from grasping.real.cell import RealCell
from grasping.real.cell_config import RealCellConfig
from grasping.real.drivers import MissingDriverError
from grasping.real.faults import CellFault, FaultKind
from grasping.real.gripper import Robotiq2F85
from grasping.real.heightmap import Intrinsics
from grasping.real.reset import ResetSequence, TwoBoxLayout, two_box_reset
from grasping.types import Grasp
from tests.real_rig import RecordingRTDE, URCapServer, boxes_ground_truth, looking_down, render_boxes

K = Intrinsics(width=1280, height=720, fx=915.0, fy=913.0, cx=641.3, cy=358.7)
CFG = RealCellConfig.preset("cpu")  # 96 px heightmap
TABLE = CFG.table_z_m
BOXES = [(0.50, -0.05, 0.03, 0.02, 0.4, 0.0, 0.04), (0.62, 0.06, 0.025, 0.025, 0.0, 0.0, 0.025)]
COLOURS = [(220, 40, 40), (40, 220, 40)]
CAM = looking_down([0.55, -0.02, TABLE + 0.72], yaw_deg=92.0, tilt_x_deg=4.0, tilt_y_deg=-3.0)


class SyntheticD415:
    """Renders the same still scene every capture (the scene is not changed by these tests' picks)."""

    def __init__(self):
        self.depth, self.rgb = render_boxes(CAM, K, BOXES, COLOURS, table_z=TABLE)
        self.intrinsics = K
        self.captures = 0

    def capture(self):
        self.captures += 1
        return Frame(rgb=self.rgb, depth_m=self.depth.astype(np.float32), intrinsics=K)

    def status(self):
        return {"streaming": True, "serial": "synthetic"}


@pytest.fixture(scope="module")
def camera():
    return SyntheticD415()


@pytest.fixture
def calibration_file(tmp_path):
    cal = Calibration(cam_to_base=tuple(map(tuple, CAM)), depth_scale=1.0, intrinsics=K, rms_residual_m=0.0003)
    return save_calibration(cal, tmp_path / "calibration.json")


@pytest.fixture
def hardware():
    server = URCapServer(object_at=120)
    fake = RecordingRTDE()
    yield server, fake
    server.close()


def make_cell(calibration_file, hardware, camera, **overrides):
    server, fake = hardware
    cfg = RealCellConfig(**{**{"image_px": 96, "calibration_path": str(calibration_file)}, **overrides})
    arm = UR5eArm(fake, fake, limits=cfg.limits, poll_s=0.0)
    gripper = Robotiq2F85("127.0.0.1", server.port)
    return RealCell(cfg, arm=arm, gripper=gripper, camera=camera)


def test_corrupt_calibration_stops_the_cell_at_construction(tmp_path, hardware, camera):
    server, fake = hardware
    bad = tmp_path / "calibration.json"
    data = Calibration(cam_to_base=tuple(map(tuple, CAM)), intrinsics=K).to_dict()
    data["depth_scale"] = 0.0
    bad.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=r"calibration.json: field 'depth_scale'") as info:
        make_cell(bad, hardware, camera)
    assert info.value.file == str(bad)
    assert fake.calls == [] and server.log == []  # refused before any device was touched


def test_calibration_at_another_resolution_is_refused(tmp_path, hardware, camera):
    small = Intrinsics(width=848, height=480, fx=606.0, fy=605.0, cx=423.0, cy=241.0)
    path = save_calibration(Calibration(cam_to_base=tuple(map(tuple, CAM)), intrinsics=small), tmp_path / "c.json")
    with pytest.raises(CalibrationError, match="field 'intrinsics': calibrated at 848x480"):
        make_cell(path, hardware, camera)


def test_reset_step_outside_the_limits_is_refused_at_construction(calibration_file, hardware, camera):
    reset = ResetSequence.from_dict(
        {
            "name": "bad",
            "steps": [
                {"op": "gripper", "position": "open"},
                {"op": "move", "at": {"x": 0.55, "y": 0.0, "z": 0.30}},
                {"op": "move", "at": {"x": 0.55, "y": 0.0, "z": 0.01}, "note": "into the floor"},
            ],
        }
    )
    with pytest.raises(MotionRefused, match=r"reset 'bad' step 2 \(into the floor\): target z=0.0100"):
        make_cell(calibration_file, hardware, camera, reset=reset)
    assert hardware[1].calls == []


def test_observe_and_pick(calibration_file, hardware, camera):
    server, fake = hardware
    cell = make_cell(calibration_file, hardware, camera)
    assert isinstance(cell, Cell)
    with cell:
        assert fake.sent_motions()[-1][0] == "moveJ_IK"  # homed on entry
        obs = cell.observe()
        gt, near_edge = boxes_ground_truth(cell.workspace, BOXES)
        assert obs.depth_m.shape == (96, 96) and np.abs(obs.depth_m - gt)[~near_edge].max() <= 0.002
        # grasp the taller box at its centre, fingers across its short side
        r, c = cell.workspace.metre_to_pixel(BOXES[0][0], BOXES[0][1])
        grasp = Grasp(row=r, col=c, angle_index=4, n_angles=16)
        n_before = len(fake.sent_motions())
        outcome = cell.pick(grasp)
        assert outcome.success and outcome.info["object_status"] == "DETECTED_CLOSING"
        x, y, z, yaw = outcome.pose
        assert z == pytest.approx(TABLE + 0.04 - CFG.grasp_depth_m, abs=0.002)
        assert math.remainder(yaw - gripper_yaw(AngleGrid(16).angle(4)), math.pi) == pytest.approx(0.0, abs=1e-9)
        moves = fake.sent_motions()[n_before:]
        assert [m[0] for m in moves] == [
            "moveL",
            "moveL",
            "moveL",
            "moveJ_IK",
            "moveJ_IK",
        ]  # above, down, up, drop, home
        down = moves[1][1][0]
        assert down[:3] == pytest.approx([x, y, z]) and tool_tilt(down) == pytest.approx(0.0, abs=1e-9)
        assert moves[0][1][0][2] == pytest.approx(z + CFG.approach_m)
        assert moves[3][1][0] == pytest.approx(list(CFG.drop_pose))
        # the fingers were opened fully before the grasp and closed with the configured force
        sets = [line for line in server.log if line.startswith("SET POS")]
        assert sets[:2] == ["SET POS 0 SPE 255 FOR 150 GTO 1", f"SET POS 255 SPE 255 FOR {CFG.grasp_force} GTO 1"]
        # nothing held: no drop
        server.object_at = None
        n_before = len(fake.sent_motions())
        miss = cell.pick(grasp)
        assert not miss.success and [m[0] for m in fake.sent_motions()[n_before:]] == [
            "moveL",
            "moveL",
            "moveL",
            "moveJ_IK",
        ]
        st = cell.status()
        assert st["picks"] == 2 and st["successes"] == 1 and st["gripper"]["active"]
        with pytest.raises(ValueError, match="outside the graspable area"):
            cell.pick(Grasp(row=1, col=50, angle_index=0, n_angles=16))


def test_reset_runs_its_steps_and_checks_the_box_is_held(calibration_file, hardware, camera):
    server, fake = hardware
    reset = two_box_reset(TwoBoxLayout(settle_s=0.0))
    cell = make_cell(calibration_file, hardware, camera, reset=reset)
    with cell:
        n_before = len(fake.sent_motions())
        cell.reset_scene()
        moves = [m[1][0] for m in fake.sent_motions()[n_before:]]
        planned = [list(s.pose) for s in reset.steps if s.op == "move"] + [list(CFG.home_pose)]
        assert np.allclose(moves, planned)
        grips = [line.split()[2] for line in server.log if line.startswith("SET POS")][-3:]
        assert grips == ["0", "255", "0"]  # open, take the handle, release
        server.object_at = None  # the small box is not where it should be
        with pytest.raises(CellFault, match="expected the gripper to be holding") as info:
            cell.reset_scene()
        assert info.value.kind == FaultKind.GRIPPER and cell.status()["last_fault"]


def test_protective_stop_during_a_pick(calibration_file, hardware, camera):
    server, fake = hardware
    cell = make_cell(calibration_file, hardware, camera)
    with cell:
        r, c = cell.workspace.metre_to_pixel(BOXES[1][0], BOXES[1][1])
        fake.on_poll = lambda: setattr(fake, "protective", fake.target is not None and fake.target[2] < 0.1)
        with pytest.raises(CellFault) as info:
            cell.pick(Grasp(row=r, col=c, angle_index=0, n_angles=16))
        assert info.value.kind == FaultKind.PROTECTIVE_STOP and "protective" in cell.status()["last_fault"]
        assert cell.status()["picks"] == 0


def test_config_file_and_presets(tmp_path, calibration_file):
    path = tmp_path / "cell.yaml"
    path.write_text(
        f"robot_host: 192.0.2.10\ncalibration_path: {calibration_file.name}\ncamera: {{fps: 30}}\n"
        "limits: {x_m: [0.2, 0.9], y_m: [-0.4, 0.5], z_m: [0.02, 0.5]}\n"
    )
    cfg = RealCellConfig.from_file(path, scale="smoke")
    assert cfg.image_px == 64 and cfg.camera.fps == 30 and cfg.limits.x_m == (0.2, 0.9)
    assert cfg.calibration_path == str(calibration_file.resolve())
    path.write_text("robot_hots: 1.2.3.4\n")
    with pytest.raises(ValueError, match="unknown field 'robot_hots'"):
        RealCellConfig.from_file(path)
    with pytest.raises(ValueError, match="allowed: \\['cpu', 'paper', 'smoke'\\]"):
        RealCellConfig.preset("huge")
    assert RealCellConfig.preset("paper").workspace.size_px == 338


def test_reset_sequence_files_and_their_errors(tmp_path):
    seq = two_box_reset()
    as_json = tmp_path / "reset.json"
    as_json.write_text(json.dumps(seq.to_dict()))
    assert ResetSequence.from_file(as_json) == seq
    as_yaml = tmp_path / "reset.yaml"
    as_yaml.write_text(
        "name: tiny\nsteps:\n  - {op: gripper, position: open}\n"
        "  - {op: move, at: {x: 0.5, y: 0.0, z: 0.3, yaw: 0.5}, speed: 0.1}\n"
        "  - {op: wait, seconds: 0.5}\n  - {op: gripper, position: close, expect: holding}\n"
    )
    tiny = ResetSequence.from_file(as_yaml)
    assert [s.op for s in tiny.steps] == ["gripper", "move", "wait", "gripper"] and tiny.steps[3].position == 255
    assert tiny.steps[1].pose[:3] == (0.5, 0.0, 0.3) and tool_tilt(tiny.steps[1].pose) == pytest.approx(0.0, abs=1e-9)
    for step, message in [
        ({"op": "jump"}, r"reset step 1: field 'op'='jump': must be one of"),
        ({"op": "move", "pose": [0.5, 0.0, 0.3]}, r"reset step 1 \(move\): field 'pose'=.*6 finite numbers"),
        ({"op": "move", "at": {"x": 0.5, "y": 0.0}}, r"reset step 1 \(move\): field 'at'"),
        ({"op": "gripper", "position": 300}, r"reset step 1 \(gripper\): field 'position'=300"),
        ({"op": "gripper", "position": 0, "expect": "maybe"}, r"field 'expect'='maybe'"),
        ({"op": "wait", "seconds": -1}, r"reset step 1 \(wait\): field 'seconds'=-1"),
        ({"op": "wait", "seconds": 1, "speed": 2}, r"unknown field 'speed'"),
    ]:
        with pytest.raises(ValueError, match=message):
            ResetSequence.from_dict({"steps": [{"op": "gripper", "position": 0}, step]}, source="reset.yaml")


def test_importing_the_real_cell_loads_no_driver():
    code = (
        "import sys, grasping.real, grasping.real.cell, grasping.types\n"
        "loaded = [m for m in ('rtde_control', 'rtde_receive', 'pyrealsense2', 'ray', 'mlflow') if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_camera_without_the_driver_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as on a machine without the real extra
    with pytest.raises(MissingDriverError, match=r"pyrealsense2.*pip install 'grasping-student\[real\]'"):
        D415Camera(CameraConfig()).start()
    with pytest.raises(ValueError, match="not a D415 depth mode"):
        CameraConfig(width=1920, height=1080)
