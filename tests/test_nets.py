"""The rotation wrapper and the backbones: geometry conventions, equivariance, batching, padding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from grasping.geometry import AngleGrid, closing_axis_px
from grasping.learning.config import NetConfig
from grasping.nets import RotationNet, build_backbone, padded_side, rotate_images
from tests.learning_rigs import BarDetector

torch.set_num_threads(1)
SIZE = 64


def render_bar(
    size: int,
    centre: tuple[float, float],
    phi: float,
    *,
    length: int = 21,
    width: int = 3,
    height_m: float = 0.03,
    supersample: int = 4,
) -> np.ndarray:
    """A heightmap with one bar across which a grasp at angle ``phi`` closes (anti-aliased)."""
    r = (np.arange(size * supersample) + 0.5) / supersample - 0.5
    rr, cc = np.meshgrid(r, r, indexing="ij")
    d_row, d_col = closing_axis_px(phi)
    dr, dc = rr - centre[0], cc - centre[1]
    across = dr * d_row + dc * d_col
    along = dr * d_col - dc * d_row
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    return (inside.reshape(size, supersample, size, supersample).mean((1, 3)) * height_m).astype(np.float32)


def turn_point(p: tuple[float, float], alpha: float, size: int) -> tuple[float, float]:
    """Where pixel ``p`` goes when the image turns counter-clockwise (as displayed) by ``alpha``."""
    c = (size - 1) / 2
    dr, dc = p[0] - c, p[1] - c
    return (c + math.cos(alpha) * dr - math.sin(alpha) * dc, c + math.cos(alpha) * dc + math.sin(alpha) * dr)


class Recorder(nn.Module):
    """A backbone that keeps its input (to inspect what the wrapper feeds it) and scores zero."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.zeros(()))
        self.seen: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.seen = x.detach().clone()
        return x * self.scale


def best(scores: torch.Tensor) -> tuple[int, int, int]:
    k, r, c = np.unravel_index(int(scores.argmax()), tuple(scores.shape))
    return int(k), int(r), int(c)


def test_padded_side_is_the_rotated_diagonal_rounded_to_32() -> None:
    assert padded_side(338, 338) == 480  # the paper's heightmaps
    assert padded_side(64, 64) == 96
    assert padded_side(96, 96) == 160
    assert padded_side(48, 64) == 96


def test_rotate_images_turns_counter_clockwise_as_displayed() -> None:
    img = torch.zeros(1, 1, 32, 32)
    img[0, 0, 16, 28] = 1.0  # right of the centre
    turned = rotate_images(img, torch.tensor([math.pi / 2]))
    assert torch.equal(turned, torch.rot90(img, 1, dims=(-2, -1)))  # numpy/torch rot90: counter-clockwise
    assert turned[0, 0, 3, 16] == 1.0  # now above the centre


@pytest.mark.parametrize("n_angles", [16, 64])
def test_turning_the_scene_by_grid_angle_k_shifts_the_best_angle_by_k(n_angles: int) -> None:
    net = RotationNet(BarDetector(length=21)).eval()
    j0, p0 = 3, (24.0, 38.0)
    # Every shift on the 16 grid; on the 64 grid a spread of them (odd, prime, past 90 degrees, last).
    shifts = range(16) if n_angles == 16 else [1, 2, 5, 7, 11, 16, 23, 31, 32, 40, 47, 53, 63]
    for k in shifts:
        alpha = AngleGrid(n_angles).angle(k)
        pk = turn_point(p0, alpha, SIZE)
        depth = torch.from_numpy(render_bar(SIZE, pk, AngleGrid(n_angles).angle(j0) + alpha))[None, None]
        with torch.no_grad():
            scores = net(depth, torch.arange(n_angles)[None], n_angles)[0]
        kk, r, c = best(scores)
        assert kk == (j0 + k) % n_angles, f"scene turned by {k}: best angle {kk}, expected {(j0 + k) % n_angles}"
        assert abs(r - pk[0]) <= 1.5 and abs(c - pk[1]) <= 1.5, f"k={k}: best pixel {(r, c)}, bar at {pk}"


def test_equivariance_holds_for_any_angle_subset_per_sample() -> None:
    """Each sample asks for its own subset (one angle, a pair, the deployed 16 of 64, a random 16...):
    the best in the subset is the turned label whenever it is asked for, and every map is the full
    grid's map of that angle."""
    net = RotationNet(BarDetector(length=21)).eval()
    rng = np.random.default_rng(0)
    n, j0, p0 = 64, 8, (40.0, 26.0)
    shifts = [0, 4, 12, 20, 36, 52]  # multiples of 4: the turned label stays on the 16-subgrid
    expected = [(j0 + k) % n for k in shifts]
    depth = torch.from_numpy(
        np.stack(
            [render_bar(SIZE, turn_point(p0, AngleGrid(n).angle(k), SIZE), AngleGrid(n).angle(j0 + k)) for k in shifts]
        )
    )[:, None]
    with torch.no_grad():
        full = net(depth, torch.arange(n).expand(len(shifts), n), n)
    for size in (1, 2, 16):
        subsets = []
        for b, want in enumerate(expected):
            if size == 16 and b % 2 == 0:
                subsets.append(AngleGrid(n).subgrid(16))
            else:
                others = [int(a) for a in rng.permutation(n) if a != want][: size - 1]
                subsets.append([int(a) for a in rng.permutation(others + [want])])  # label at any slot
        index = torch.tensor(subsets)
        with torch.no_grad():
            scores = net(depth, index, n)
        assert scores.shape == (len(shifts), size, SIZE, SIZE)
        for b in range(len(shifts)):
            assert int(index[b, best(scores[b])[0]]) == expected[b], (size, b)
            torch.testing.assert_close(scores[b], full[b, index[b]])


@pytest.mark.parametrize("role", ["grasp", "proxy"])
def test_smoke_backbones_give_one_map_per_requested_angle(role: str) -> None:
    config = NetConfig.preset("smoke", role=role)
    net = RotationNet.from_config(config).eval()
    depth = torch.rand(3, 1, 48, 64) * 0.05  # not square: the wrapper pads to a square anyway
    index = torch.randint(0, 64, (3, 5))
    with torch.no_grad():
        out = net(depth, index, 64)
    assert out.shape == (3, 5, 48, 64)
    assert torch.isfinite(out).all()
    # One batched call equals the released code's per-angle loop.
    with torch.no_grad():
        loop = torch.stack([net(depth, index[:, j : j + 1], 64)[:, 0] for j in range(5)], 1)
    torch.testing.assert_close(out, loop, rtol=1e-4, atol=1e-4)
    backbone = build_backbone(config)
    assert backbone(torch.zeros(2, 1, 96, 96)).shape == (2, 1, 96, 96)


def test_gradients_reach_the_backbone_through_both_rotations() -> None:
    net = RotationNet.from_config(NetConfig.preset("smoke"))
    out = net(torch.rand(2, 1, 32, 32) * 0.05, torch.tensor([[0, 17], [40, 63]]), 64)
    out[:, :, 10, 12].sum().backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)


def test_padding_is_table_at_eval_and_noise_only_while_training() -> None:
    rec = Recorder()
    net = RotationNet(rec, depth_mean_m=0.01, depth_std_m=0.02, pad_noise_m=0.01)
    depth = torch.full((1, 1, 64, 64), 0.05)
    side, top = 96, 16
    table = (0.0 - 0.01) / 0.02
    block = (0.05 - 0.01) / 0.02
    index = torch.tensor([[0, 8]])  # 0 and 45 degrees

    net.eval()
    net(depth, index, 32)
    seen = rec.seen
    assert seen.shape == (2, 1, side, side)
    assert torch.allclose(seen[0, 0, top : top + 64, top : top + 64], torch.tensor(block))
    assert torch.allclose(seen[0, 0, :top], torch.tensor(table))  # padding is the table, no noise
    assert torch.allclose(seen[1, 0, 0, :], torch.tensor(table))

    net.train()
    net(depth, index, 32)
    seen = rec.seen
    inside = seen[0, 0, top : top + 64, top : top + 64]
    assert torch.allclose(inside, torch.tensor(block))  # real pixels are never noised
    pad = seen[0, 0, :top] - table
    assert 0.4 < float(pad.std()) < 0.6  # 0.01 m noise / 0.02 m std
    assert abs(float(seen[1, 0, 48, 48]) - block) < 1e-5  # the rotated image's centre is still real


def test_normalisation_and_round_trip_with_an_identity_backbone() -> None:
    class Identity(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unused = nn.Parameter(torch.zeros(()))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x

    net = RotationNet(Identity(), depth_mean_m=0.01, depth_std_m=0.02).eval()
    depth = torch.rand(2, 1, 40, 40) * 0.05
    out = net(depth, torch.tensor([[0, 16], [16, 0]]), 32)  # 0 and 90 degrees: exact rotations
    want = (depth[:, 0] - 0.01) / 0.02
    torch.testing.assert_close(out[:, 0], want)
    torch.testing.assert_close(out[:, 1], want)


@pytest.mark.parametrize(
    "depth_shape, index, message",
    [
        ((2, 64, 64), [[0], [1]], "depth must be"),
        ((2, 1, 64, 64), [[0]], "angle_indices must be"),
        ((2, 1, 64, 64), [[0], [64]], r"\[0, 63\]"),
        ((2, 1, 64, 64), [[0], [-1]], r"\[0, 63\]"),
    ],
)
def test_bad_inputs_name_what_is_allowed(depth_shape: tuple[int, ...], index: list[list[int]], message: str) -> None:
    net = RotationNet(BarDetector(length=21)).eval()
    with pytest.raises(ValueError, match=message):
        net(torch.zeros(depth_shape), torch.tensor(index), 64)


def test_net_config_validates_and_names_presets() -> None:
    with pytest.raises(ValueError, match="allowed: smoke, cpu, paper"):
        NetConfig.preset("huge")
    with pytest.raises(ValueError, match="role"):
        NetConfig.preset("smoke", role="critic")
    with pytest.raises(ValueError, match="NetConfig.encoder_depth=6"):
        NetConfig(encoder_depth=6)
    with pytest.raises(ValueError, match="NetConfig.decoder_channels=40"):
        NetConfig(architecture="fpn", decoder_channels=40)
    paper = NetConfig.preset("paper")
    assert (paper.architecture, paper.encoder_name) == ("fpn", "resnet50")
    proxy = NetConfig.preset("paper", role="proxy")
    assert (proxy.architecture, proxy.encoder_name) == ("unet", "resnet50")
