"""The deployment policy: 16 angles, margins excluded, argmax grasp with its score."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grasping.geometry import AngleGrid, Workspace, closing_axis_px
from grasping.learning.config import NetConfig
from grasping.learning.persist import load_model, save_model
from grasping.nets import RotationNet
from grasping.policy import GraspPolicy, affordance_maps
from grasping.types import Grasp, Observation
from tests.learning_rigs import BarDetector

torch.set_num_threads(1)
SIZE = 80
WORKSPACE = Workspace(size_px=SIZE, side_m=0.45, margin_m=0.06)  # 11 px margins at 80 px


def add_bar(
    depth: np.ndarray,
    centre: tuple[float, float],
    phi: float,
    height_m: float,
    length: int = 17,
    width: int = 3,
    supersample: int = 4,
) -> np.ndarray:
    size = depth.shape[0]
    r = (np.arange(size * supersample) + 0.5) / supersample - 0.5
    rr, cc = np.meshgrid(r, r, indexing="ij")
    d_row, d_col = closing_axis_px(phi)
    dr, dc = rr - centre[0], cc - centre[1]
    inside = (np.abs(dr * d_col - dc * d_row) <= length / 2) & (np.abs(dr * d_row + dc * d_col) <= width / 2)
    bar = inside.reshape(size, supersample, size, supersample).mean((1, 3)) * height_m
    return np.maximum(depth, bar.astype(np.float32))


def perfect_model() -> RotationNet:
    return RotationNet(BarDetector(), depth_mean_m=0.0, depth_std_m=0.01)


def test_policy_takes_the_best_deployed_angle_and_ignores_the_margins() -> None:
    grid16 = AngleGrid(16)
    depth = np.zeros((SIZE, SIZE), np.float32)
    depth = add_bar(depth, (40.0, 36.0), grid16.angle(5), 0.03)  # inside the graspable area
    depth = add_bar(depth, (40.0, 5.0), grid16.angle(0), 0.05)  # taller, but in the left margin
    policy = GraspPolicy(perfect_model(), workspace=WORKSPACE)
    grasp = policy(Observation(depth_m=depth, workspace=WORKSPACE))
    assert isinstance(grasp, Grasp)
    assert (grasp.n_angles, grasp.angle_index) == (16, 5)
    assert abs(grasp.row - 40) <= 1 and abs(grasp.col - 36) <= 1
    assert WORKSPACE.in_graspable(grasp.row, grasp.col)
    assert 0 < grasp.score <= 1
    scores = policy.scores(depth)
    assert scores.shape == (16, SIZE, SIZE)
    assert scores.sum() == pytest.approx(1.0, rel=1e-4)  # softmax over deployed angles and graspable pixels
    assert not scores[:, ~WORKSPACE.graspable_mask()].any()
    assert policy.model_indices == list(range(0, 64, 4))
    # Without margins the taller bar in the band wins: the exclusion is what moved the grasp.
    open_ws = Workspace(size_px=SIZE, side_m=0.45, margin_m=0.0)
    wide = GraspPolicy(perfect_model(), workspace=open_ws)(Observation(depth_m=depth, workspace=open_ws))
    assert wide.angle_index == 0 and wide.col < WORKSPACE.margin_px


def test_policy_runs_a_saved_model_and_checks_its_input(tmp_path) -> None:
    torch.manual_seed(0)
    net = RotationNet.from_config(NetConfig.preset("smoke"))
    model = load_model(save_model(net, tmp_path / "teacher.pt"))
    policy = GraspPolicy(model, workspace=WORKSPACE, score="raw")
    depth = add_bar(np.zeros((SIZE, SIZE), np.float32), (30.0, 50.0), 0.3, 0.03)
    grasp = policy(Observation(depth_m=depth, workspace=WORKSPACE))
    assert 0 <= grasp.angle_index < 16 and WORKSPACE.in_graspable(grasp.row, grasp.col)
    assert grasp.score == pytest.approx(float(policy.scores(depth).max()))
    with pytest.raises(ValueError, match=r"shape \(64, 64\)"):
        policy(Observation(depth_m=np.zeros((64, 64), np.float32), workspace=WORKSPACE))
    bad = depth.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        policy(Observation(depth_m=bad, workspace=WORKSPACE))
    with pytest.raises(ValueError, match="must divide"):
        GraspPolicy(model, workspace=WORKSPACE, n_angles_deploy=24)


def test_affordance_maps_for_visualisation() -> None:
    depth = add_bar(np.zeros((SIZE, SIZE), np.float32), (40.0, 40.0), AngleGrid(64).angle(8), 0.03)
    model = perfect_model()
    raw = affordance_maps(model, depth, [0, 8, 40])
    assert raw.shape == (3, SIZE, SIZE)
    assert int(np.argmax(raw.max(axis=(1, 2)))) == 1  # the bar's own angle scores highest
    soft = affordance_maps(model, depth, [0, 8, 40], activation="softmax")
    assert soft.sum() == pytest.approx(1.0, rel=1e-4)
    sig = affordance_maps(model, depth, [8], activation="sigmoid")
    assert ((sig >= 0) & (sig <= 1)).all()
    with pytest.raises(ValueError, match="angle_index=64"):
        affordance_maps(model, depth, [64])


def test_chunked_scoring_is_the_same_policy_and_chunk_1_is_the_per_angle_loop():
    import torch

    from grasping.learning.config import NetConfig
    from grasping.nets import RotationNet
    from grasping.policy import deploy_chunk

    torch.manual_seed(0)
    model = RotationNet.from_config(NetConfig.preset("smoke", role="grasp")).eval()
    ws = Workspace(size_px=64)
    depth = np.random.default_rng(3).uniform(0, 0.05, (64, 64)).astype(np.float32)
    whole = GraspPolicy(model, workspace=ws).scores(depth)
    with torch.inference_mode():  # the released code's loop: one wrapper call per deployed angle
        x = torch.from_numpy(depth)[None, None]
        loop = torch.cat([model(x, torch.tensor([[k]]), 64) for k in range(0, 64, 4)], dim=1)[0].numpy()
    one = GraspPolicy(model, workspace=ws, chunk_size=1)
    np.testing.assert_allclose(one.scores(depth), whole, rtol=1e-4, atol=1e-7)
    loop_policy = np.exp(loop - loop[:, ws.graspable_mask()].max())  # the loop's maps through the same softmax
    loop_policy = np.where(ws.graspable_mask(), loop_policy, 0) / np.where(ws.graspable_mask(), loop_policy, 0).sum()
    np.testing.assert_allclose(one.scores(depth), loop_policy, rtol=1e-4, atol=1e-9)
    obs = Observation(depth_m=depth, workspace=ws)
    best = GraspPolicy(model, workspace=ws)(obs)
    for chunk in (1, 3, 16):
        got = GraspPolicy(model, workspace=ws, chunk_size=chunk)(obs)
        assert (got.row, got.col, got.angle_index) == (best.row, best.col, best.angle_index)
        assert got.score == pytest.approx(best.score, rel=1e-4)
    assert deploy_chunk(device="cpu", image_px=338) == 1 and deploy_chunk(device="cpu", image_px=64) is None
    assert deploy_chunk(device="cuda", image_px=338) is None
    with pytest.raises(ValueError, match="chunk_size=0"):
        GraspPolicy(model, workspace=ws, chunk_size=0)
