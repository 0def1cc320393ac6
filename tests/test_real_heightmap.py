"""RGB-D -> heightmap against ground truth: boxes of known size and pose, rendered through a pinhole camera.

The depth image is ray-cast (tests/real_rig.py) (table plane plus yawed boxes, one of them stacked) through a tilted
camera with D415-like intrinsics; the heightmap must match the boxes' true top-down heights to 2 mm
everywhere except within 1 px of a box edge.
"""

import numpy as np
import pytest

from grasping.geometry import Workspace
from grasping.real.heightmap import Intrinsics, back_project, project, rgbd_to_heightmap
from tests.real_rig import boxes_ground_truth, looking_down, render_boxes

TABLE_Z = 0.05  # the box bottom sits 5 cm above the robot base plane
WS = Workspace(size_px=338, x_min_m=0.30, y_min_m=-0.225)  # 0.45 m square, in the robot base frame
K = Intrinsics(width=1280, height=720, fx=915.0, fy=913.0, cx=641.3, cy=358.7)

# (centre x, centre y, half size along its own x, half size along its own y, yaw, bottom z, top z) above the table
BOXES = [
    (0.42, -0.10, 0.030, 0.020, 0.3, 0.0, 0.045),
    (0.60, 0.09, 0.050, 0.035, -0.7, 0.0, 0.030),
    (0.605, 0.085, 0.015, 0.015, 0.2, 0.030, 0.055),  # stacked on the one before, its shadow on that box
    (0.50, 0.12, 0.025, 0.060, 1.2, 0.0, 0.020),
    (0.68, -0.13, 0.020, 0.020, 0.0, 0.0, 0.070),
]
COLOURS = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (200, 30, 200)]


def camera_pose() -> np.ndarray:
    """Camera 0.72 m above the table, looking down, tilted by 8 and 5 degrees and turned by 95 degrees."""
    return looking_down([0.55, 0.03, TABLE_Z + 0.72])


@pytest.fixture(scope="module")
def scene():
    pose = camera_pose()
    depth, rgb = render_boxes(pose, K, BOXES, COLOURS, table_z=TABLE_Z)
    gt, near_edge = boxes_ground_truth(WS, BOXES)
    return pose, depth, rgb, gt, near_edge


def test_heightmap_matches_ground_truth_within_1px_and_2mm(scene):
    pose, depth, rgb, gt, near_edge = scene
    rng = np.random.default_rng(0)
    sensed = np.round(depth * 1000.0) / 1000.0  # the D415's z16 stream counts whole millimetres
    sensed[rng.random(depth.shape) < 0.02] = 0.0  # 2% missing returns
    hmap, cmap = rgbd_to_heightmap(sensed, rgb, intrinsics=K, cam_to_base=pose, workspace=WS, table_z_m=TABLE_Z)
    assert hmap.shape == (338, 338) and hmap.dtype == np.float32 and not np.isnan(hmap).any()
    err = np.abs(hmap - gt)
    far = ~near_edge
    print(
        f"\nheightmap error away from edges (1 mm quantised depth, 2% dropouts): max {err[far].max() * 1000:.2f} mm, "
        f"mean {err[far].mean() * 1000:.3f} mm; pixels within 1 px of an edge: {near_edge.sum()} of {err.size}"
    )
    assert err[far].max() <= 0.002
    # the stacked box reads as its own top, not as the box below it
    r, c = WS.metre_to_pixel(BOXES[2][0], BOXES[2][1])
    assert hmap[r, c] == pytest.approx(BOXES[2][6], abs=0.002)
    # colour follows the heightmap: box centres carry their box's colour
    r, c = WS.metre_to_pixel(BOXES[0][0], BOXES[0][1])
    assert tuple(cmap[r, c]) == COLOURS[0]
    assert cmap.dtype == np.uint8 and cmap.shape == (338, 338, 3)


def test_heightmap_under_gaussian_depth_noise(scene):
    pose, depth, rgb, gt, near_edge = scene
    rng = np.random.default_rng(2)
    noisy = depth + rng.normal(0.0, 0.001, depth.shape)  # 1 mm RMS, about a D415's at 0.7 m
    hmap, _ = rgbd_to_heightmap(noisy, rgb, intrinsics=K, cam_to_base=pose, workspace=WS, table_z_m=TABLE_Z)
    err = np.abs(hmap - gt)[~near_edge]
    # keeping the highest of the few points per pixel lifts the noise's upper tail: most pixels stay within 2 mm
    share = float((err <= 0.002).mean())
    print(
        f"\nwith 1 mm depth noise: {share:.4f} of pixels within 2 mm, mean error {err.mean() * 1000:.3f} mm, "
        f"max {err.max() * 1000:.2f} mm"
    )
    assert share >= 0.9 and err.mean() <= 0.0005


def test_depth_scale_corrects_a_sensor_that_reads_long(scene):
    pose, depth, rgb, gt, near_edge = scene
    scale = 0.985  # the sensor reports 1/0.985 of the true distance
    hmap, _ = rgbd_to_heightmap(
        depth / scale, rgb, intrinsics=K, cam_to_base=pose, workspace=WS, depth_scale=scale, table_z_m=TABLE_Z
    )
    assert np.abs(hmap - gt)[~near_edge].max() <= 0.002
    # uncorrected, the table reads about 1 cm too low and the boxes too short: the check above is not vacuous
    wrong, _ = rgbd_to_heightmap(depth / scale, rgb, intrinsics=K, cam_to_base=pose, workspace=WS, table_z_m=TABLE_Z)
    assert np.abs(wrong - gt)[~near_edge].max() > 0.005


def test_occlusion_shadows_are_filled_with_the_lower_surface(scene):
    pose, depth, rgb, gt, near_edge = scene
    # a reference plane 1 cm below the table makes the table read 1 cm, so that unfilled holes (0) stand out
    lowered = dict(intrinsics=K, cam_to_base=pose, workspace=WS, table_z_m=TABLE_Z - 0.01)
    raw, _ = rgbd_to_heightmap(depth, None, fill_holes=False, **lowered)
    filled, cmap = rgbd_to_heightmap(depth, None, **lowered)
    assert cmap is None
    holes = (raw == 0) & ~near_edge
    on_table = holes & (gt == 0)
    on_box = holes & (gt > 0)
    print(f"\nshadow pixels: {on_table.sum()} on the table, {on_box.sum()} on the box under the stacked one")
    assert on_table.sum() > 100 and on_box.sum() > 10  # both kinds of shadow exist in this scene
    assert np.abs(filled - 0.01 - gt)[on_table | on_box].max() <= 0.002
    assert np.abs(filled - 0.01 - gt)[~near_edge].max() <= 0.002


def test_pinhole_round_trip_and_bad_input():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.3, 1.0, (K.height, K.width))
    pts = back_project(depth, K)
    uv = project(pts, K)
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    assert np.allclose(uv[..., 0], u) and np.allclose(uv[..., 1], v)
    with pytest.raises(ValueError, match="does not match the intrinsics"):
        rgbd_to_heightmap(depth[:10], None, intrinsics=K, cam_to_base=np.eye(4), workspace=WS, table_z_m=0.0)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="cam_to_base: rotation block is not orthonormal"):
        rgbd_to_heightmap(depth, None, intrinsics=K, cam_to_base=bad, workspace=WS, table_z_m=0.0)
    with pytest.raises(ValueError, match=r"Intrinsics\.fx"):
        Intrinsics(width=640, height=480, fx=-1.0, fy=500.0, cx=320.0, cy=240.0)
    # an empty capture (no return at all) is an empty table, not NaN
    hmap, _ = rgbd_to_heightmap(
        np.zeros((K.height, K.width)), None, intrinsics=K, cam_to_base=np.eye(4), workspace=WS, table_z_m=0.0
    )
    assert (hmap == 0).all()
