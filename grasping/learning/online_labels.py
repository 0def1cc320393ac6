"""The released code's student recipe: pseudo-labels made online, by the teacher, on every training batch.

The offline recipe (``pseudo_labels.py``) labels each scene once before the student trains, from K angles
drawn per scene. The authors' released code instead labels each (augmented) batch as it trains: K of
the 64 angles drawn for the batch, the teacher's top-n grasps with the proximity ban, and the n-th best
taken with n drawn uniformly in 1..N for the batch (the project's notes on the released code,
``../shared/PAPER-NOTES.md`` beside the checkout). So a scene seen in two epochs gets two draws of
angles and of n, and its label follows the augmentation exactly. ``OnlineLabelLoss`` wraps the imitation
loss with that labelling; the draws come from torch's generator, which ``fit`` seeds per epoch, so a run
resumed from an epoch's checkpoint draws what an uninterrupted one would.

The n = 2 mask bug of the released code (it can return the top-1 grasp) is not reproduced: the n-th
label here is the n-th grasp after n - 1 bans.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from grasping.learning.pseudo_labels import top_n_with_ban

LossFn = Callable[[nn.Module, dict[str, Tensor]], Tensor]


@dataclass
class OnlineLabelLoss:
    """``base`` (the imitation loss) on the teacher's labels of each batch, made as the released code does."""

    base: LossFn
    teacher: nn.Module
    """The trained teacher; kept in eval mode, never updated."""
    angles_sampled: int
    """K: angles of the grid the teacher scores per batch (the released code: 16)."""
    top_n: int
    """N: the label is the n-th best grasp, n drawn uniformly in 1..N per batch (1: the argmax)."""
    n_angles: int
    ban_radius_px: int
    """Half-width of the window banned around each chosen pixel before the next (top-n)."""
    allowed_mask: np.ndarray | None = None
    """(H, W) bool: pixels a label may take (the graspable area), or None for every pixel."""

    def __post_init__(self) -> None:
        if not 1 <= self.angles_sampled <= self.n_angles:
            raise ValueError(f"OnlineLabelLoss.angles_sampled={self.angles_sampled}: must be in [1, {self.n_angles}]")
        if self.top_n < 1:
            raise ValueError(f"OnlineLabelLoss.top_n={self.top_n}: must be at least 1")
        self.teacher.eval()
        for p in self.teacher.parameters():
            p.requires_grad_(False)

    def label(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with the teacher's label in place of its own (``success`` 1 everywhere)."""
        depth = batch["depth"]
        size, device = int(depth.shape[0]), depth.device
        # one draw of angles and of n for the whole batch, as get_idxs and nth_top in the released code
        angles = torch.randperm(self.n_angles)[: self.angles_sampled].sort().values.to(device)
        nth = int(torch.randint(1, self.top_n + 1, ()).item())
        self.teacher.to(device)
        with torch.inference_mode():
            scores = self.teacher(depth, angles.expand(size, -1), self.n_angles).float()
            if self.allowed_mask is not None:
                banned = torch.from_numpy(~np.asarray(self.allowed_mask, dtype=bool)).to(device)
                scores = scores.masked_fill(banned, float("-inf"))
            slot, row, col, value = top_n_with_ban(scores, top_n=nth, ban_radius_px=self.ban_radius_px)
        # where the bans left nothing for the n-th pick, fall back to the best the scene has
        pick = torch.where(
            torch.isfinite(value[:, -1]),
            torch.full((size,), nth - 1, device=device),
            torch.zeros(size, dtype=torch.long, device=device),
        )
        at = pick[:, None]
        return {
            **batch,
            "row": row.gather(1, at)[:, 0].clone(),
            "col": col.gather(1, at)[:, 0].clone(),
            "angle_index": angles[slot.gather(1, at)[:, 0]].clone(),
            "success": torch.ones(size, dtype=torch.float32, device=device),
        }

    def __call__(self, model: nn.Module, batch: dict[str, Tensor]) -> Tensor:
        return self.base(model, self.label(batch))
