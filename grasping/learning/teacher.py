"""Algorithm 1 (teacher by imitation) and the loss the student reuses.

``forward_pair`` scores the labelled angle and one distant angle, Softmax3D turns both maps into one
distribution over (angle, row, col), and the loss is the BCE between that distribution's mass at the
labelled grasp and the success label (the student: its pseudo-label, always 1).

The distant angle is drawn uniformly among grid indices at least ``min_steps`` away (released code:
more than 10 of 64). With ``wrap`` the distance goes around the circle of angles, which is what angle
geometry says (index 63 is next to 0); the released code measured it without wrapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from grasping.learning.config import TrainConfig


def angle_distance(a: Tensor, b: Tensor, *, n_angles: int, wrap: bool = True) -> Tensor:
    """Grid steps between angle indices (around the circle with ``wrap``)."""
    d = (a - b).abs()
    return torch.minimum(d, n_angles - d) if wrap else d


def sample_distant_angles(
    angle_index: Tensor,
    *,
    n_angles: int = 64,
    min_steps: int = 11,
    wrap: bool = True,
    generator: torch.Generator | None = None,
) -> Tensor:
    """One index per sample, uniform among those at least ``min_steps`` grid steps from ``angle_index``."""
    grid = torch.arange(n_angles, device=angle_index.device)
    allowed = angle_distance(grid[None, :], angle_index.reshape(-1, 1), n_angles=n_angles, wrap=wrap) >= min_steps
    if not bool(allowed.any(1).all()):
        raise ValueError(
            f"sample_distant_angles: no index is {min_steps} steps from some of {angle_index.tolist()} "
            f"on a {n_angles} grid (wrap={wrap})"
        )
    return torch.multinomial(allowed.float(), 1, generator=generator).reshape(angle_index.shape)


def forward_pair(
    model: nn.Module,
    depth: Tensor,
    angle_index: Tensor,
    *,
    n_angles: int = 64,
    min_steps: int = 11,
    wrap: bool = True,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Raw scores (B, 2, H, W) at [labelled angle, distant angle], and the distant indices (B,)."""
    distant = sample_distant_angles(angle_index, n_angles=n_angles, min_steps=min_steps, wrap=wrap, generator=generator)
    return model(depth, torch.stack([angle_index, distant], 1), n_angles), distant


def log_softmax3d(scores: Tensor) -> Tensor:
    """Log of Softmax3D: one softmax per sample over all its (angle, row, col) scores."""
    flat = scores.reshape(scores.shape[0], -1)
    return torch.log_softmax(flat, 1).reshape(scores.shape)


def softmax3d(scores: Tensor) -> Tensor:
    """Softmax3D (B, K, H, W): the scores of each sample as one distribution over grasps."""
    return log_softmax3d(scores).exp()


def softmax3d_bce(scores: Tensor, *, slot: Tensor, row: Tensor, col: Tensor, target: Tensor) -> Tensor:
    """Mean BCE between Softmax3D(scores) at ``[b, slot, row, col]`` and ``target``.

    Computed in log space: ``log p`` and ``log(1 - p)`` are differences of log-sum-exps, so a target
    probability of 1e-6 (a 64-angle map at 338 px has 7e6 cells) still gives exact gradients.
    """
    batch, _, height, width = scores.shape
    flat = scores.reshape(batch, -1)
    index = (slot * height * width + row * width + col).reshape(batch, 1).long()
    lse = torch.logsumexp(flat, 1)
    log_p = flat.gather(1, index)[:, 0] - lse
    others = flat.scatter(1, index, float("-inf"))
    log_not_p = torch.logsumexp(others, 1) - lse
    target = target.to(scores.dtype)
    return -(target * log_p + (1 - target) * log_not_p).mean()


@dataclass(frozen=True)
class ImitationLoss:
    """Algorithm 1's loss on a batch of the data contract (teacher: labels; student: pseudo-labels)."""

    n_angles: int = 64
    """Angle grid of the labels and of the model."""
    min_steps: int = 11
    """Least grid distance of forward_pair's second angle."""
    wrap: bool = True
    """Measure that distance around the circle of angles."""

    @classmethod
    def from_config(cls, config: TrainConfig) -> ImitationLoss:
        return cls(n_angles=config.n_angles, min_steps=config.distant_min_steps, wrap=config.distant_wrap)

    def __call__(self, model: nn.Module, batch: dict[str, Tensor]) -> Tensor:
        angle = batch["angle_index"].long()
        scores, _ = forward_pair(
            model, batch["depth"], angle, n_angles=self.n_angles, min_steps=self.min_steps, wrap=self.wrap
        )
        zeros = torch.zeros_like(angle)
        return softmax3d_bce(scores, slot=zeros, row=batch["row"], col=batch["col"], target=batch["success"])
