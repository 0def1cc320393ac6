"""Hand-eye calibration: recover a known camera pose and depth scale from noisy synthetic observations.

The procedure test runs ``collect_calibration`` end to end against a synthetic rig: an arm that goes
where it is told (with 0.03 mm repeatability noise) and a camera that renders the checkerboard marker on
the tool through a pinhole model (anti-aliased, with image noise and 1 mm depth noise, depth reading 1%
long). The real detector (OpenCV) finds the marker in those images.
"""

import json
import math

import cv2
import numpy as np
import pytest

from grasping.real.calibration import Calibration, CalibrationError, load_calibration, save_calibration
from grasping.real.hand_eye import (
    MarkerObservation,
    calibrate,
    calibration_grid,
    checkerboard_detector,
    collect_calibration,
    pose_to_matrix,
    run_calibration,
)
from grasping.real.heightmap import Intrinsics
from tests.real_rig import rot

K = Intrinsics(width=848, height=480, fx=606.0, fy=605.0, cx=423.2, cy=241.7)  # a D415 mode
TRUE_SCALE = 0.99  # the sensor reads 1/0.99 of the true depth
MARKER_OFFSET = (0.01, 0.02, -0.015)  # board centre in the tool frame (tool z points down: 1.5 cm above the TCP)
SQUARE_M = 0.02


def true_camera_pose():
    t = np.eye(4)
    t[:3, :3] = (
        rot("z", math.radians(-88))
        @ rot("x", math.radians(12))
        @ rot("y", math.radians(4))
        @ np.diag([1.0, -1.0, -1.0])
    )
    t[:3, 3] = [0.52, -0.04, 0.78]
    return t


def rotation_error_deg(a, b):
    r = a[:3, :3].T @ b[:3, :3]
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))


class Frame:
    def __init__(self, rgb, depth_m, intrinsics):
        self.rgb, self.depth_m, self.intrinsics = rgb, depth_m, intrinsics


class SyntheticRig:
    """Arm plus camera: the arm moves the board, the camera renders it (stands in for hardware we cannot have)."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.cam = true_camera_pose()
        self.base_to_cam = np.linalg.inv(self.cam)
        self.pose = None
        u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
        self.rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
        d = self.rays @ self.cam[:3, :3].T
        self.table_depth = (0.0 - self.cam[2, 3]) / d[..., 2]

    # robot side
    def move_to(self, pose):
        self.pose = list(pose)

    def tcp_pose(self):
        noisy = np.array(self.pose, dtype=np.float64)
        noisy[:3] += self.rng.normal(0, 0.00003, 3)
        return noisy.tolist()

    # camera side
    def capture(self):
        tool = pose_to_matrix(self.pose)
        centre = (tool @ np.array([*MARKER_OFFSET, 1.0]))[:3]
        ax, ay, normal = tool[:3, 0], tool[:3, 1], tool[:3, 2]
        half = 3 * SQUARE_M  # 4x4 squares plus a one-square white border
        corners = [centre + sx * half * ax + sy * half * ay for sx in (-1, 1) for sy in (-1, 1)]
        pc = np.array([(self.base_to_cam @ np.array([*c, 1.0]))[:3] for c in corners])
        uv = pc[:, :2] / pc[:, 2:] * [K.fx, K.fy] + [K.cx, K.cy]
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 3
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, K.width), min(v1, K.height)
        rgb = np.full((K.height, K.width), 120.0)
        depth = self.table_depth.copy()
        # 4x4 supersampling inside the board's bounding box: anti-aliased edges give sub-pixel corners
        ss = 4
        uu, vv = np.meshgrid(np.arange(u0, u1, 1 / ss) + (0.5 / ss - 0.5), np.arange(v0, v1, 1 / ss) + (0.5 / ss - 0.5))
        rays = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu)], axis=-1) @ self.cam[:3, :3].T
        o = self.cam[:3, 3]
        lam = ((centre - o) @ normal) / (rays @ normal)
        hit = o + lam[..., None] * rays
        a = (hit - centre) @ ax
        b = (hit - centre) @ ay
        on_board = (np.abs(a) < half) & (np.abs(b) < half)
        inner = (np.abs(a) < 2 * SQUARE_M) & (np.abs(b) < 2 * SQUARE_M)
        black = inner & ((np.floor(a / SQUARE_M) + np.floor(b / SQUARE_M)) % 2 == 0)
        val = np.where(on_board, np.where(black, 20.0, 235.0), 120.0)
        h, w = v1 - v0, u1 - u0
        rgb[v0:v1, u0:u1] = val.reshape(h, ss, w, ss).mean(axis=(1, 3))
        lam_px = lam[ss // 2 :: ss, ss // 2 :: ss]  # depth along the optical axis equals the ray parameter
        board_px = on_board[ss // 2 :: ss, ss // 2 :: ss]
        depth[v0:v1, u0:u1] = np.where(board_px, lam_px, depth[v0:v1, u0:u1])
        rgb = np.clip(rgb + self.rng.normal(0, 2.0, rgb.shape), 0, 255).astype(np.uint8)
        depth = (depth + self.rng.normal(0, 0.001, depth.shape)) / TRUE_SCALE
        return Frame(np.repeat(rgb[..., None], 3, axis=2), depth, K)


def test_procedure_recovers_the_camera_pose_within_1mm_and_half_a_degree():
    rig = SyntheticRig()
    grid = calibration_grid(x_m=(0.50, 0.71), y_m=(-0.16, 0.08), z_m=(0.12, 0.32), counts=(4, 4, 3))
    # vary the wrist a little so the board is not always square to the image
    grid = [
        p[:3] + (cv2.Rodrigues(rot("z", 0.4 * (i % 3 - 1)) @ rot("x", math.pi))[0].ravel().tolist())
        for i, p in enumerate(grid)
    ]
    obs = collect_calibration(
        rig, rig, grid, checkerboard_detector((3, 3)), marker_offset_tool=MARKER_OFFSET, settle_s=0.0
    )
    assert len(obs) >= 40  # nearly every pose sees the marker
    fit = calibrate(obs, intrinsics=K, camera_serial="synthetic")
    est, true = fit.calibration.pose, true_camera_pose()
    t_err = float(np.linalg.norm(est[:3, 3] - true[:3, 3]))
    r_err = rotation_error_deg(est, true)
    print(
        f"\ncalibration from {len(obs)} rendered views: camera position error {t_err * 1000:.3f} mm, "
        f"rotation error {r_err:.4f} deg, depth scale {fit.calibration.depth_scale:.5f} (true {TRUE_SCALE}), "
        f"RMS residual {fit.calibration.rms_residual_m * 1000:.3f} mm"
    )
    assert t_err < 0.001 and r_err < 0.5
    assert fit.calibration.depth_scale == pytest.approx(TRUE_SCALE, abs=0.002)


def test_run_calibration_writes_the_file_the_cell_loads(tmp_path):
    rig = SyntheticRig(seed=5)
    rig.intrinsics, rig.serial = K, "D415-0001"
    grid = calibration_grid(x_m=(0.50, 0.71), y_m=(-0.16, 0.08), z_m=(0.15, 0.30), counts=(3, 3, 2))
    path = tmp_path / "cell" / "calibration.json"
    fit = run_calibration(
        rig, rig, grid, checkerboard_detector((3, 3)), path=path, marker_offset_tool=MARKER_OFFSET, settle_s=0.0
    )
    loaded = load_calibration(path)
    assert loaded == fit.calibration and loaded.camera_serial == "D415-0001" and loaded.intrinsics == K
    assert loaded.n_observations == 18 and np.linalg.norm(loaded.pose[:3, 3] - true_camera_pose()[:3, 3]) < 0.002


def test_fit_rejects_an_outlier_and_recovers_the_pose():
    rng = np.random.default_rng(3)
    true = true_camera_pose()
    inv = np.linalg.inv(true)
    pts = rng.uniform([0.35, -0.2, 0.05], [0.7, 0.15, 0.35], size=(40, 3))
    obs = []
    for i, p in enumerate(pts):
        pc = (inv @ np.array([*p, 1.0]))[:3]
        uv = pc[:2] / pc[2] * [K.fx, K.fy] + [K.cx, K.cy] + rng.normal(0, 0.3, 2)  # detector noise
        z = pc[2] / TRUE_SCALE + rng.normal(0, 0.0004)  # 1 mm depth noise after a 5x5 median
        if i == 7:
            z += 0.05  # a misread depth (the marker's edge): must be rejected, not averaged in
        measured = ((uv[0] - K.cx) * z / K.fx, (uv[1] - K.cy) * z / K.fy, z)
        obs.append(MarkerObservation(point_cam=measured, point_base=tuple(p)))
    fit = calibrate(obs)
    assert fit.used[7] is False and sum(fit.used) == 39
    est = fit.calibration.pose
    t_err, r_err = float(np.linalg.norm(est[:3, 3] - true[:3, 3])), rotation_error_deg(est, true)
    print(
        f"\ncalibration from 39 noisy point pairs (one outlier rejected): position error {t_err * 1000:.3f} mm, "
        f"rotation error {r_err:.4f} deg, depth scale {fit.calibration.depth_scale:.5f}"
    )
    assert t_err < 0.001 and r_err < 0.5
    assert fit.calibration.depth_scale == pytest.approx(TRUE_SCALE, abs=0.002)
    with pytest.raises(ValueError, match="at least 6"):
        calibrate(obs[:5])
    line = [
        MarkerObservation(point_cam=(0.0, 0.0, 0.5 + 0.01 * i), point_base=(0.5, 0.0, 0.3 - 0.01 * i)) for i in range(8)
    ]
    with pytest.raises(ValueError, match="on a line"):
        calibrate(line)


def test_calibration_file_round_trip(tmp_path):
    cal = Calibration(
        cam_to_base=tuple(map(tuple, true_camera_pose())),
        depth_scale=0.99,
        rms_residual_m=0.0004,
        n_observations=48,
        camera_serial="123",
        intrinsics=K,
        created_utc="2025-01-01T00:00:00+00:00",
    )
    path = save_calibration(cal, tmp_path / "calibration.json")
    assert load_calibration(path) == cal


@pytest.mark.parametrize(
    "edit, field, message",
    [
        (lambda d: d["cam_to_base"][0].__setitem__(0, 3.0), "cam_to_base", "not orthonormal"),
        (lambda d: d.__setitem__("cam_to_base", [[1, 0, 0], [0, 1, 0]]), "cam_to_base", "4x4"),
        (lambda d: d["cam_to_base"][3].__setitem__(2, 0.5), "cam_to_base", "last row"),
        (lambda d: d.__setitem__("depth_scale", 3.0), "depth_scale", r"\[0.8, 1.25\]"),
        (lambda d: d.__setitem__("depth_scale", "1.0"), "depth_scale", "must be a number"),
        (lambda d: d.__setitem__("rms_residual_m", 0.02), "rms_residual_m", "redo it"),
        (lambda d: d.__setitem__("intrinsics", {"width": 848}), "intrinsics", "missing"),
        (lambda d: d.__setitem__("camera_pose", 1), "camera_pose", "unknown field"),
        (lambda d: d.pop("cam_to_base"), "cam_to_base", "missing"),
        (lambda d: d.__setitem__("version", 7), "version", "reads 1"),
    ],
)
def test_corrupt_calibration_file_is_refused_naming_file_and_field(tmp_path, edit, field, message):
    good = Calibration(cam_to_base=tuple(map(tuple, true_camera_pose())), intrinsics=K)
    data = good.to_dict()
    edit(data)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(path)
    assert info.value.field == field and str(path) in str(info.value) and repr(field) in str(info.value)


def test_unreadable_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="cannot be read"):
        load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "grasping-student/camera-calibration", "version": 1, ')
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(bad)
