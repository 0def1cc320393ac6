"""The scripted labellers: a human-like oracle from ground truth and an exploring robot policy."""

import math

import numpy as np
import pytest

from grasping.episode import run_epoch
from grasping.geometry import AngleGrid, gripper_yaw
from grasping.sim import SimCell, SimConfig
from grasping.sim.labellers import ExploringPolicy, HumanLikeOracle, grasp_axes, image_angle_of_yaw


def test_narrow_side_of_a_rotated_cuboid():
    # a 6 x 3 cm footprint turned by 30 degrees: the narrow side is across the short edge
    yaw = math.radians(30)
    r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    pts = np.array([[sx * 0.03, sy * 0.015] for sx in (-1, 1) for sy in (-1, 1)]) @ r.T + [0.01, 0.02]
    cx, cy, axis_yaw, width = grasp_axes(pts)[0]
    assert (cx, cy) == pytest.approx((0.01, 0.02), abs=1e-9)
    assert width == pytest.approx(0.03, abs=1e-3)
    assert abs(math.cos(axis_yaw - (yaw + math.pi / 2))) == pytest.approx(1.0, abs=1e-3)


def test_image_angle_round_trip():
    for phi in np.linspace(0, math.pi, 17, endpoint=False):
        assert image_angle_of_yaw(gripper_yaw(phi)) == pytest.approx(phi, abs=1e-9)


@pytest.mark.parametrize("n_angles", [16, 64])
def test_oracle_grasps_an_isolated_block_across_its_narrow_side(n_angles):
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        w = cell.world
        w.empty_scene()
        body = w.add_block("cuboid", position=(-0.03, 0.04, 0.0175), yaw=0.7)
        w.settle(0.3)
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(1), n_angles=n_angles)
        g = oracle(cell.observe())
        assert g.n_angles == n_angles
        x, y = cell.workspace.pixel_to_metre(g.row, g.col)
        assert math.hypot(x + 0.03, y - 0.04) < 0.015
        # closing across the block's local y axis, within the oracle's noise and the grid's step
        short = w.block_state(body).rotation @ np.array([0.0, 1.0, 0.0])
        yaw = gripper_yaw(AngleGrid(n_angles).angle(g.angle_index))
        assert abs(math.cos(yaw) * short[0] + math.sin(yaw) * short[1]) > math.cos(math.radians(25))
        assert cell.pick(g).success


def test_oracle_clearly_beats_the_explorer():
    cfg = SimConfig.preset("smoke")
    rates = {}
    for name in ("human", "robot"):
        with SimCell(cfg, seed=21) as cell:
            rng = np.random.default_rng(0)
            policy = HumanLikeOracle(cell, rng=rng) if name == "human" else ExploringPolicy(cell, rng=rng)
            outs = []
            while len(outs) < 40:
                outs += run_epoch(cell, policy, max_picks=40 - len(outs))
            for o in outs:
                assert cell.workspace.in_graspable(o.grasp.row, o.grasp.col)
            rates[name] = np.mean([o.success for o in outs])
    assert rates["human"] >= 0.6
    assert rates["robot"] <= rates["human"] - 0.1, rates


def test_labeller_errors():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        with pytest.raises(ValueError, match="n_angles=0"):
            HumanLikeOracle(cell, rng=np.random.default_rng(0), n_angles=0)
        with pytest.raises(ValueError, match="mode='greedy'"):
            ExploringPolicy(cell, rng=np.random.default_rng(0), mode="greedy")
        with pytest.raises(ValueError, match="SimCell or SimWorld"):
            HumanLikeOracle(object(), rng=np.random.default_rng(0))
        g = ExploringPolicy(rng=np.random.default_rng(0), n_angles=16, mode="random")(cell.observe())
        assert cell.workspace.in_graspable(g.row, g.col) and 0 <= g.angle_index < 16


def test_labeller_rates_count_every_attempt_and_say_why_failures_failed():
    from grasping.sim.labeller_rates import measure

    r = measure(config=SimConfig.preset("smoke"), labeller="robot", attempts=12, seed=2)
    assert r.attempts == 12 and r.epochs >= 1
    assert sum(r.failures.values()) == r.attempts - r.successes > 0
    assert set(r.failures) <= {"blocked", "closed_empty", "slipped"}
    lo, hi = r.interval
    assert lo <= r.rate <= hi and r.as_dict()["wilson95"] == [round(lo, 4), round(hi, 4)]
    with pytest.raises(ValueError, match="labeller='teacher'"):
        measure(config=SimConfig.preset("smoke"), labeller="teacher", attempts=1, seed=0)
