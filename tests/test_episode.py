"""The picking protocol: empty-scene detection, epochs, five failures, collecting attempts."""

import numpy as np
import pytest

from grasping.episode import collect_attempts, is_empty, run_epoch
from grasping.geometry import Workspace
from grasping.sim import SimCell, SimConfig
from grasping.sim.labellers import HumanLikeOracle
from grasping.types import Grasp, Observation


def test_is_empty_counts_only_the_graspable_area():
    ws = Workspace(size_px=100)
    depth = np.zeros((100, 100), np.float32)
    assert is_empty(Observation(depth_m=depth, workspace=ws))
    depth[:, :5] = 0.05  # blocks in the margin do not count
    assert is_empty(Observation(depth_m=depth, workspace=ws))
    mask = ws.graspable_mask()
    n = int(mask.sum())
    idx = np.flatnonzero(mask.ravel())
    depth.ravel()[idx[: int(0.02 * n)]] = 0.03  # exactly 2%: still "empty" (98% background)
    assert is_empty(Observation(depth_m=depth, workspace=ws))
    depth.ravel()[idx[: int(0.02 * n) + 2]] = 0.03
    assert not is_empty(Observation(depth_m=depth, workspace=ws))
    depth.ravel()[idx[:]] = 0.0015  # within the 2 mm background tolerance
    assert is_empty(Observation(depth_m=depth, workspace=ws))
    with pytest.raises(ValueError, match="shape"):
        is_empty(Observation(depth_m=np.zeros((10, 10)), workspace=ws))
    with pytest.raises(ValueError, match="empty_fraction=1.5"):
        is_empty(Observation(depth_m=depth, workspace=ws), empty_fraction=1.5)


def test_empty_scene_detection_in_the_sim():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        assert not is_empty(cell.observe())  # a fresh scene
        w = cell.world
        w.empty_scene()
        assert is_empty(cell.observe())
        w.add_block("plank", position=(0.0, 0.0, 0.01), scale=1.25)  # 4% of the graspable area
        w.settle(0.3)
        assert not is_empty(cell.observe())
        w.clear_blocks()
        w.add_block("cuboid", position=(0.0, 0.2, 0.0175))  # in the margin only
        w.settle(0.3)
        obs = cell.observe()
        assert obs.depth_m.max() > 0.03 and is_empty(obs)


def _far_corner_policy(obs: Observation) -> Grasp:
    m = obs.workspace.margin_px
    return Grasp(row=m, col=m, angle_index=0, n_angles=16)


def test_epoch_ends_after_five_failures_and_resets():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        w = cell.world
        w.empty_scene()
        w.add_block("plank", position=(0.05, 0.05, 0.01), scale=1.25)
        w.settle(0.3)
        scene = w.scene_index
        seen = []
        outcomes = run_epoch(cell, _far_corner_policy, on_pick=lambda o, g, out: seen.append(out))
        assert len(outcomes) == 5 and not any(o.success for o in outcomes)
        assert outcomes[-1].info["epoch_end"] == "failures" and seen == outcomes
        assert w.scene_index == scene + 1 and len(w.blocks) == cell.config.n_blocks


def test_epoch_until_empty_then_reset_and_max_picks_leaves_the_scene():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(0), n_angles=16)
        part = run_epoch(cell, oracle, max_picks=2)
        assert len(part) == 2 and part[-1].info["epoch_end"] == "max_picks"
        assert cell.world.scene_index == 0
        rest = run_epoch(cell, oracle)
        assert rest[-1].info["epoch_end"] in ("empty", "failures")
        assert cell.world.scene_index == 1
        with pytest.raises(ValueError, match="max_consecutive_failures=0"):
            run_epoch(cell, oracle, max_consecutive_failures=0)


@pytest.mark.parametrize("labeller, n_angles", [("human", 64), ("robot", 16)])
def test_collect_attempts(labeller, n_angles):
    cfg = SimConfig.preset("smoke")
    attempts = collect_attempts(
        config=cfg, seed=3, n_attempts=14, labeller=labeller, n_angles=n_angles, scene_prefix="t-"
    )
    assert len(attempts) == 14
    assert len({a.scene_id for a in attempts}) == 14 and all(a.scene_id.startswith("t-s3-") for a in attempts)
    ws = cfg.workspace
    for a in attempts:
        assert a.source == labeller and a.n_angles == n_angles and 0 <= a.angle_index < n_angles
        assert ws.in_graspable(a.row, a.col)
        assert a.depth_m.shape == (64, 64) and a.rgb.shape == (64, 64, 3)
        assert a.depth_m.max() > 0.002
    # the pre-pick image differs from pick to pick: the scene changed in between
    assert not np.array_equal(attempts[0].depth_m, attempts[1].depth_m)
    again = collect_attempts(config=cfg, seed=3, n_attempts=14, labeller=labeller, n_angles=n_angles, scene_prefix="t-")
    assert [(a.row, a.col, a.angle_index, a.success) for a in again] == [
        (a.row, a.col, a.angle_index, a.success) for a in attempts
    ]


def test_collect_attempts_bad_labeller():
    with pytest.raises(ValueError, match="labeller='teacher'"):
        collect_attempts(config=SimConfig.preset("smoke"), seed=0, n_attempts=1, labeller="teacher")


def test_collected_attempts_round_trip_through_the_dataset_format(tmp_path):
    from grasping.data import read_dataset, write_dataset

    cfg = SimConfig.preset("smoke")
    human = collect_attempts(config=cfg, seed=5, n_attempts=6, labeller="human", scene_prefix="h")
    robot = collect_attempts(config=cfg, seed=6, n_attempts=6, labeller="robot", scene_prefix="r")
    write_dataset(tmp_path / "ds", human + robot, workspace=cfg.workspace, n_angles=64)
    table = read_dataset(tmp_path / "ds")
    assert len(table) == 12 and table.n_angles == 64 and table.workspace == cfg.workspace
    for i, a in enumerate(human + robot):
        assert (table.scene_id[i], table.source[i]) == (a.scene_id, a.source)
        assert (table.row[i], table.col[i], table.angle_index[i], bool(table.success[i])) == (
            a.row,
            a.col,
            a.angle_index,
            a.success,
        )
        np.testing.assert_array_equal(table.depth[i], a.depth_m)
        np.testing.assert_array_equal(table.rgb[i], a.rgb)
