"""Picks in the simulated cell: where the gripper goes, when a grasp succeeds, and what bad input does."""

import math

import numpy as np
import pytest

from grasping.geometry import AngleGrid, closing_axis_px, gripper_yaw
from grasping.sim import SimCell, SimConfig
from grasping.types import Grasp


@pytest.fixture(scope="module")
def cell():
    with SimCell(SimConfig.preset("smoke"), seed=0) as c:
        yield c


def _narrow_angle(cell, body):
    """Image-convention angle that closes across the block's local y (its narrow side for a cuboid)."""
    axis = cell.world.block_state(body).rotation @ np.array([0.0, 1.0, 0.0])
    return math.atan2(-axis[0], axis[1]) % math.pi


@pytest.mark.parametrize("n_angles, k", [(16, 0), (16, 5), (64, 41), (7, 3)])
def test_grasp_lands_where_the_geometry_says(cell, n_angles, k):
    cell.world.empty_scene()
    ws = cell.workspace
    m = ws.margin_px
    row, col = m + 7, ws.size_px - m - 12
    out = cell.pick(Grasp(row=row, col=col, angle_index=k, n_angles=n_angles))
    x, y = ws.pixel_to_metre(row, col)
    phi = AngleGrid(n_angles).angle(k)
    assert out.pose[0] == pytest.approx(float(x)) and out.pose[1] == pytest.approx(float(y))
    assert math.cos(out.pose[3] - gripper_yaw(phi)) == pytest.approx(1.0)
    # the physical fingers, at the bottom of the descent: centred on the pixel, closing along its axis
    left, right = np.array(out.info["fingers_m"])
    mid = (left + right) / 2
    assert abs(mid[0] - x) < 1e-3 and abs(mid[1] - y) < 1e-3
    d_row, d_col = closing_axis_px(phi)
    axis = (right - left)[:2] / np.linalg.norm((right - left)[:2])
    assert abs(abs(axis @ np.array([d_row, d_col])) - 1.0) < 1e-3  # row -> x, col -> y
    assert np.linalg.norm(right - left) == pytest.approx(cell.config.stroke_m, abs=1e-3)
    # on an empty table the fingertips go down to their lowest allowed height, and nothing is lifted
    assert out.info["tip_reached_m"] == pytest.approx(cell.config.min_tip_height_m, abs=2.5e-3)
    assert out.success is False


@pytest.mark.parametrize("block_type, yaw", [("cuboid", 0.4), ("cube", 2.0), ("cylinder", 0.0), ("plank", 1.2)])
def test_centred_grasp_succeeds_and_one_beside_fails(cell, block_type, yaw):
    w = cell.world
    w.empty_scene()
    pos = (0.031, -0.022, 0.02)
    body = w.add_block(block_type, position=pos, yaw=yaw)
    w.settle(0.5)
    phi = _narrow_angle(cell, body)
    out = cell.pick(cell.grasp_at(pos[0], pos[1], phi, n_angles=64))
    assert out.success, out.info
    assert out.info["lifted_types"] == [block_type]
    assert body not in w.blocks and w.output_box[-1].body == body

    w.empty_scene()
    body = w.add_block(block_type, position=pos, yaw=yaw)
    w.settle(0.5)
    # 8 cm along the block's narrow axis: the fingers close on the table beside it
    u = np.array([math.cos(gripper_yaw(phi)), math.sin(gripper_yaw(phi))])
    bx, by = np.array(pos[:2]) + 0.08 * u
    out = cell.pick(cell.grasp_at(float(bx), float(by), phi, n_angles=64))
    assert not out.success
    assert body in w.blocks


@pytest.mark.parametrize(
    "density, friction, held", [(600.0, 0.05, True), (5000.0, 0.05, False), (5000.0, 0.8, True), (20000.0, 0.8, False)]
)
def test_heavy_slippery_blocks_slide_out_of_the_fingers(cell, density, friction, held):
    """Grasps fail for physical reasons: friction against weight, under the fingers' force limit."""
    w = cell.world
    w.empty_scene()
    body = w.add_block("cuboid", position=(0.0, 0.0, 0.0175), friction=friction, density_kg_m3=density)
    w.settle(0.3)
    out = cell.pick(cell.grasp_at(0.0, 0.0, 0.0, n_angles=16))  # centred, closing across the 3.5 cm side
    # the fingers closed on the block every time: a failure here is a slip, not a miss
    assert out.info["opening_closed_m"] == pytest.approx(0.035, abs=0.002)
    assert out.success is held and (body in w.blocks) is not held


@pytest.mark.parametrize(
    "grasp, message",
    [
        (Grasp(row=-1, col=30, angle_index=0, n_angles=16), "Grasp.row=-1: outside"),
        (Grasp(row=30, col=64, angle_index=0, n_angles=16), "Grasp.col=64: outside"),
        (Grasp(row=2, col=30, angle_index=0, n_angles=16), "margin"),
        (Grasp(row=30, col=30, angle_index=16, n_angles=16), "angle_index=16"),
        (Grasp(row=30, col=30, angle_index=-1, n_angles=16), "angle_index=-1"),
        (Grasp(row=30, col=30, angle_index=0, n_angles=0), "n_angles=0"),
        (Grasp(row=float("nan"), col=30, angle_index=0, n_angles=16), "Grasp.row=nan"),
        (Grasp(row=30.5, col=30, angle_index=0, n_angles=16), "must be an integer"),
        (Grasp(row=30, col=30, angle_index=0, n_angles=16, score=float("inf")), "Grasp.score"),
    ],
)
def test_bad_grasps_are_refused_and_the_cell_stays_usable(cell, grasp, message):
    cell.world.empty_scene()
    body = cell.world.add_block("cuboid", position=(0.0, 0.0, 0.0175))
    cell.world.settle(0.3)
    picks = cell.picks
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        cell.pick(grasp)
    assert cell.picks == picks and body in cell.world.blocks
    out = cell.pick(cell.grasp_at(0.0, 0.0, _narrow_angle(cell, body), n_angles=16))
    assert out.success


def test_grasp_at_rejects_non_finite(cell):
    with pytest.raises(ValueError, match="y_m=nan"):
        cell.grasp_at(0.0, float("nan"), 0.0)


def test_cell_protocol_and_status():
    from grasping.cell import Cell

    cell = SimCell(SimConfig.preset("smoke"), seed=1)
    assert isinstance(cell, Cell)
    assert cell.status()["connected"] is False
    with cell:
        st = cell.status()
        assert st["connected"] and st["scene_index"] == 0 and st["blocks_left"] == cell.config.n_blocks
        cell.home()
        cell.stop()
        assert cell.workspace.size_px == 64
    assert cell.status()["connected"] is False
    with pytest.raises(ValueError, match="seed=-1"):
        SimCell(SimConfig.preset("smoke"), seed=-1)
