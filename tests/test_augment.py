"""Augmentation keeps the grasp on the object with the right angle; the torch dataset is deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from grasping.data import AugmentConfig, GraspTable, augment, rotate, translate
from grasping.data.torch_dataset import GraspDataset
from grasping.geometry import AngleGrid, Workspace, closing_axis_px
from grasping.types import Attempt

torch.set_num_threads(1)
N_ANGLES = 16
SIZE = 72
HEIGHT = 0.03


def bar_scene(k: int, centre=(30.0, 41.0), half_length=22.0, half_width=2.0) -> np.ndarray:
    """A long thin bar whose long axis is perpendicular to grasp angle ``k``'s closing axis, centred at ``centre``."""
    phi = AngleGrid(N_ANGLES).angle(k)
    a = np.array(closing_axis_px(phi))  # fingers close across the bar
    v = np.array([a[1], -a[0]])  # the bar's long axis
    rr, cc = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    d = np.stack([rr - centre[0], cc - centre[1]], axis=-1)
    on = (np.abs(d @ v) <= half_length) & (np.abs(d @ a) <= half_width)
    return np.where(on, HEIGHT, 0.0).astype(np.float32)


def bar_axis(depth: np.ndarray) -> np.ndarray:
    """Unit (d_row, d_col) of the bar's long axis from the principal axis of its pixels."""
    pts = np.argwhere(depth > HEIGHT / 2).astype(float)
    assert len(pts) > 40, "the bar left the image"
    pts -= pts.mean(axis=0)
    _, vecs = np.linalg.eigh(pts.T @ pts)
    return vecs[:, -1]


def assert_grasp_on_bar(depth, row, col, k):
    assert 0 <= row < SIZE and 0 <= col < SIZE
    assert depth[row, col] > HEIGHT / 2, f"grasp ({row}, {col}) is off the bar"
    a = np.array(closing_axis_px(AngleGrid(N_ANGLES).angle(k)))
    # the bar's long axis must be perpendicular to the closing axis, within a quarter of a grid step (11.25 deg)
    assert abs(float(bar_axis(depth) @ a)) < math.sin(math.radians(2.8))


@pytest.mark.parametrize("k", [0, 3, 8, 13])
def test_rotation_by_every_grid_angle_keeps_the_grasp_on_the_bar(k):
    depth = bar_scene(k, centre=(35.5, 35.5))  # centred: every turn keeps the bar inside
    assert_grasp_on_bar(depth, 35, 35, k)
    for steps in range(2 * N_ANGLES):
        out = rotate(depth, 35, 35, k, N_ANGLES, steps=steps)
        assert out.angle_index == (k + steps) % N_ANGLES
        assert_grasp_on_bar(out.depth, out.row, out.col, out.angle_index)


def test_a_quarter_turn_is_exact_and_counter_clockwise_as_displayed():
    rng = np.random.default_rng(0)
    depth = rng.random((SIZE, SIZE), dtype=np.float32)
    out = rotate(depth, 5, 60, 2, N_ANGLES, steps=N_ANGLES // 2)
    np.testing.assert_array_equal(out.depth, np.rot90(depth))  # np.rot90 turns counter-clockwise on screen
    assert (out.row, out.col, out.angle_index) == (SIZE - 1 - 60, 5, 2 + N_ANGLES // 2)
    # a closing axis along the columns (k = 0) turns to one along the rows (k = n/2)
    k = rotate(depth, 5, 60, 0, N_ANGLES, steps=N_ANGLES // 2).angle_index
    assert np.allclose(closing_axis_px(AngleGrid(N_ANGLES).angle(k)), (-1, 0), atol=1e-12)


def test_translation_is_exact_and_fills_with_the_table():
    depth = bar_scene(5)
    out = translate(depth, 30, 41, 5, N_ANGLES, shift=(-7, 12))
    assert (out.row, out.col, out.angle_index) == (23, 53, 5)
    np.testing.assert_array_equal(out.depth[: SIZE - 7, 12:], depth[7:, : SIZE - 12])
    assert not out.depth[SIZE - 7 :].any() and not out.depth[:, :12].any()


@pytest.mark.parametrize("seed", range(12))
def test_random_augmentation_keeps_the_grasp_on_the_bar(seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(N_ANGLES))
    depth = bar_scene(k)
    cfg = AugmentConfig(rotate=True, full_turn=bool(seed % 2), max_shift_fraction=0.3, depth_noise_sigma_m=0.002)
    for _ in range(10):
        out = augment(depth, 30, 41, k, N_ANGLES, config=cfg, rng=rng)
        assert out.depth.shape == depth.shape and out.depth.dtype == np.float32
        assert_grasp_on_bar(out.depth, out.row, out.col, out.angle_index)


def test_large_shifts_are_redrawn_until_the_grasp_is_inside():
    rng = np.random.default_rng(1)
    depth = np.zeros((SIZE, SIZE), np.float32)
    depth[0, SIZE - 1] = 1.0  # a grasp in the corner, shifts up to the whole image
    cfg = AugmentConfig(max_shift_fraction=1.0, depth_noise_sigma_m=0.0)
    seen_steps = set()
    for _ in range(200):
        out = augment(depth, 0, SIZE - 1, 0, N_ANGLES, config=cfg, rng=rng)
        assert 0 <= out.row < SIZE and 0 <= out.col < SIZE
        seen_steps.add(out.angle_index)
    assert len(seen_steps) == N_ANGLES  # every grid turn occurs


def test_depth_noise_has_the_configured_size():
    rng = np.random.default_rng(2)
    depth = np.zeros((SIZE, SIZE), np.float32)
    cfg = AugmentConfig(rotate=False, max_shift_fraction=0.0, depth_noise_sigma_m=0.004)
    out = augment(depth, 3, 3, 0, N_ANGLES, config=cfg, rng=rng)
    assert (out.row, out.col, out.angle_index) == (3, 3, 0)
    assert out.depth.std() == pytest.approx(0.004, rel=0.05)


def test_config_validation_and_presets():
    assert AugmentConfig.preset("paper").max_shift_fraction == pytest.approx(200 / 338)
    assert AugmentConfig.preset("paper").depth_noise_sigma_m == 0.01
    assert AugmentConfig.preset("smoke").max_shift_fraction < AugmentConfig.preset("cpu").max_shift_fraction
    with pytest.raises(ValueError, match="unknown name 'gpu'; allowed: smoke, cpu, paper"):
        AugmentConfig.preset("gpu")
    with pytest.raises(ValueError, match=r"max_shift_fraction=1.5.*\[0, 1\]"):
        AugmentConfig(max_shift_fraction=1.5)
    with pytest.raises(ValueError, match="depth_noise_sigma_m=-0.1"):
        AugmentConfig(depth_noise_sigma_m=-0.1)


def bar_table(n: int = 6, n_angles: int = N_ANGLES) -> GraspTable:
    ks = [(3 * i) % N_ANGLES for i in range(n)]
    return GraspTable.from_attempts(
        [
            Attempt(
                scene_id=f"s{i}",
                depth_m=bar_scene(k),
                row=30,
                col=41,
                angle_index=k * (n_angles // N_ANGLES),
                n_angles=n_angles,
                success=bool(i % 2),
                source="human",
            )
            for i, k in enumerate(ks)
        ],
        workspace=Workspace(size_px=SIZE),
        n_angles=n_angles,
    )


def test_grasp_dataset_items_are_deterministic_per_seed_epoch_index():
    table = bar_table(n_angles=64)
    cfg = AugmentConfig(max_shift_fraction=0.3, depth_noise_sigma_m=0.002)
    ds = GraspDataset(table, n_angles=N_ANGLES, augment=cfg, seed=7)
    item = ds[1]
    assert set(item) == {"depth", "row", "col", "angle_index", "success"}
    assert item["depth"].shape == (1, SIZE, SIZE) and item["depth"].dtype == torch.float32
    assert item["row"].dtype == torch.int64 and item["row"].ndim == 0 and item["success"].dtype == torch.float32
    assert item["success"].item() == 1.0
    assert_grasp_on_bar(item["depth"][0].numpy(), int(item["row"]), int(item["col"]), int(item["angle_index"]))
    again = GraspDataset(table, n_angles=N_ANGLES, augment=cfg, seed=7)[1]
    assert all(torch.equal(item[k], again[k]) for k in item)
    ds.set_epoch(1)
    assert not torch.equal(ds[1]["depth"], item["depth"])
    ds.set_epoch(0)
    assert torch.equal(ds[1]["depth"], item["depth"])
    assert not torch.equal(GraspDataset(table, n_angles=N_ANGLES, augment=cfg, seed=8)[1]["depth"], item["depth"])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["depth"].shape == (4, 1, SIZE, SIZE) and batch["angle_index"].shape == (4,)


def test_grasp_dataset_rescales_the_table_grid_and_can_skip_augmentation():
    table = bar_table(n_angles=N_ANGLES)
    plain = GraspDataset(table, n_angles=64, augment=None, seed=0)
    assert [int(plain[i]["angle_index"]) for i in range(len(table))] == [4 * int(k) for k in table.angle_index]
    np.testing.assert_array_equal(plain[0]["depth"][0].numpy(), table.depth[0])
    coarse = GraspDataset(GraspTable.concat([bar_table(n_angles=64)]), n_angles=8, augment=None, seed=0)
    assert int(coarse[1]["angle_index"]) == (3 * 4) * 8 // 64
