"""The synthetic world of the learning tests: bars on a table. A grasp succeeds at a bar's centre with the
fingers closing across it; closing along the bar, or on the table, fails. An oriented bar detector (one
fixed Conv2d in the rotation wrapper) is the ground-truth proxy and a perfect teacher.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from grasping.geometry import AngleGrid, closing_axis_px
from grasping.learning.config import TrainConfig
from grasping.nets import RotationNet

SIZE, N_ANGLES, BAR = 64, 64, 17


def render_bar(
    centre: tuple[float, float], phi: float, height_m: float, *, length: int = BAR, width: int = 3, supersample: int = 4
) -> np.ndarray:
    """A bar across which a grasp at angle ``phi`` closes (anti-aliased heightmap)."""
    r = (np.arange(SIZE * supersample) + 0.5) / supersample - 0.5
    rr, cc = np.meshgrid(r, r, indexing="ij")
    d_row, d_col = closing_axis_px(phi)
    dr, dc = rr - centre[0], cc - centre[1]
    inside = (np.abs(dr * d_col - dc * d_row) <= length / 2) & (np.abs(dr * d_row + dc * d_col) <= width / 2)
    return (inside.reshape(SIZE, supersample, SIZE, supersample).mean((1, 3)) * height_m).astype(np.float32)


def make_scene(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[tuple[float, float], int]]]:
    depth, bars = np.zeros((SIZE, SIZE), np.float32), []
    for _ in range(int(rng.integers(1, 4))):
        centre, k = tuple(rng.uniform(16, SIZE - 17, 2)), int(rng.integers(N_ANGLES))
        depth = np.maximum(depth, render_bar(centre, AngleGrid(N_ANGLES).angle(k), float(rng.uniform(0.02, 0.04))))
        bars.append((centre, k))
    return depth, bars


def item(depth: np.ndarray, row: int, col: int, k: int, success: float) -> dict[str, torch.Tensor]:
    return {
        "depth": torch.from_numpy(depth)[None],
        "row": torch.tensor(row, dtype=torch.int64),
        "col": torch.tensor(col, dtype=torch.int64),
        "angle_index": torch.tensor(k, dtype=torch.int64),
        "success": torch.tensor(success, dtype=torch.float32),
    }


def make_attempts(n: int, seed: int, p_success: float = 0.6) -> list[dict[str, torch.Tensor]]:
    """Labelled attempts (the data contract): successes across a bar, failures along it or on the table."""
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        depth, bars = make_scene(rng)
        (cr, cc), k = bars[0]
        u = rng.random()
        if u < p_success:
            items.append(item(depth, round(cr), round(cc), k, 1.0))
        elif u < (1 + p_success) / 2:
            items.append(item(depth, round(cr), round(cc), (k + N_ANGLES // 2) % N_ANGLES, 0.0))
        else:
            free = np.argwhere(depth == 0)
            r, c = free[rng.integers(len(free))]
            items.append(item(depth, int(r), int(c), int(rng.integers(N_ANGLES)), 0.0))
    return items


class BarDetector(nn.Module):
    """One fixed oriented Conv2d: high on bars lying along the row axis (grasp angle 0)."""

    def __init__(self, length: int = BAR, width: int = 3) -> None:
        super().__init__()
        side = length + 4
        self.conv = nn.Conv2d(1, 1, side, padding=side // 2, bias=False)
        k = torch.zeros(side, side)
        c, hw, hl = side // 2, width // 2, length // 2
        k[c - hl : c + hl + 1, c - hw : c + hw + 1] = 1.0
        k[c - hl : c + hl + 1, c - hw - 3 : c - hw] = -0.5
        k[c - hl : c + hl + 1, c + hw + 1 : c + hw + 4] = -0.5
        with torch.no_grad():
            self.conv.weight.copy_((k - k.mean())[None, None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class OracleProxy(nn.Module):
    """The ground-truth affordance: the bar detector's response minus a threshold, as logits."""

    def __init__(self, threshold: float = 40.0) -> None:
        super().__init__()
        self.net = RotationNet(BarDetector(), depth_mean_m=0.0, depth_std_m=0.01)
        self.threshold = threshold

    def forward(self, depth: torch.Tensor, angles: torch.Tensor, n_angles: int = 64) -> torch.Tensor:
        return self.net(depth, angles, n_angles) - self.threshold


def smoke(role: str = "grasp", **changes: object) -> TrainConfig:
    return dataclasses.replace(TrainConfig.preset("smoke", role=role), **changes)
