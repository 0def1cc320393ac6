"""Algorithm 2's labelling step: the teacher's argmax grasps on unlabelled scenes, as batched inference.

For each scene, ``angles_sampled`` (K) distinct indices are drawn uniformly from the ``n_angles`` grid
(the paper's ablation: K = 1 ... 64), the teacher scores them in one wrapper call per batch, and the
argmax over (angle, row, col) is the label. With ``top_n`` > 1 a (2r+1) x (2r+1) window around each
chosen pixel is banned across all angles and the next argmax taken, n times.

The released code drew these labels online at every training step; here they are drawn once, before
the student trains, so that a study can store, inspect and reuse them (augmentation then turns the
label with the scene, as for human labels). Each label's ``score`` is its Softmax3D probability over
the K sampled maps, the teacher's confidence in it.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from grasping.learning.teacher import log_softmax3d


@dataclass(frozen=True)
class PseudoLabel:
    """One teacher-chosen grasp on one scene."""

    scene_index: int
    """Index of the scene in the array given to ``pseudo_label``."""
    rank: int
    """0 for the argmax, 1 for the best grasp after the first ban, ..."""
    row: int
    col: int
    angle_index: int
    """On the ``n_angles`` grid given to ``pseudo_label`` (64 in the paper)."""
    score: float
    """Softmax3D probability of this grasp over the K sampled maps."""


def sample_angle_sets(n_scenes: int, k: int, *, n_angles: int, rng: np.random.Generator) -> np.ndarray:
    """(n_scenes, k) distinct angle indices per row, uniform without replacement, ascending."""
    if not 1 <= k <= n_angles:
        raise ValueError(f"angles_sampled={k}: must be in [1, {n_angles}]")
    return np.sort(np.argsort(rng.random((n_scenes, n_angles)), axis=1)[:, :k], axis=1)


def scene_angle_sets(scene_ids: Sequence[str], k: int, *, n_angles: int, seed: int) -> np.ndarray:
    """(n_scenes, k) angle sets drawn per scene from ``(seed, scene id)``: the same scene gets the same
    angles however the scenes are batched or spread over workers (in-process and Ray Data agree)."""
    if not 1 <= k <= n_angles:
        raise ValueError(f"angles_sampled={k}: must be in [1, {n_angles}]")
    out = np.empty((len(scene_ids), k), dtype=np.int64)
    for i, scene in enumerate(scene_ids):
        rng = np.random.default_rng([int(seed), zlib.crc32(str(scene).encode())])
        out[i] = np.sort(rng.permutation(n_angles)[:k])
    return out


def top_n_with_ban(scores: Tensor, *, top_n: int, ban_radius_px: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Best ``top_n`` cells of each sample's (K, H, W) scores, banning a window after each pick.

    Returns ``slot``, ``row``, ``col`` (long) and ``value`` tensors of shape (B, top_n); a pick whose
    value is -inf means nothing was left to choose (the bans covered every allowed cell).
    """
    if top_n < 1:
        raise ValueError(f"top_n={top_n}: must be at least 1")
    if ban_radius_px < 0:
        raise ValueError(f"ban_radius_px={ban_radius_px}: must be >= 0")
    batch, k, height, width = scores.shape
    work = scores.detach().clone().reshape(batch, -1)
    rows = torch.arange(height, device=scores.device)
    cols = torch.arange(width, device=scores.device)
    picks = []
    for _ in range(top_n):
        value, flat = work.max(1)
        slot, rest = flat // (height * width), flat % (height * width)
        row, col = rest // width, rest % width
        picks.append((slot, row, col, value))
        near_r = (rows[None, :] - row[:, None]).abs() <= ban_radius_px
        near_c = (cols[None, :] - col[:, None]).abs() <= ban_radius_px
        window = (near_r[:, :, None] & near_c[:, None, :])[:, None].expand(batch, k, height, width)
        work = work.masked_fill(window.reshape(batch, -1), float("-inf"))
    slot, row, col, value = (torch.stack(parts, 1) for parts in zip(*picks))
    return slot, row, col, value


def _model_device(model: nn.Module) -> torch.device:
    param = next(model.parameters(), None)
    return param.device if param is not None else torch.device("cpu")


def pseudo_label(
    model: nn.Module,
    depths: np.ndarray,
    *,
    angles_sampled: int,
    top_n: int,
    n_angles: int = 64,
    ban_radius_px: int,
    rng: np.random.Generator | None = None,
    batch_size: int,
    allowed_mask: np.ndarray | None = None,
    angle_sets: np.ndarray | None = None,
) -> list[PseudoLabel]:
    """Teacher labels for scenes ``depths`` (N, H, W) metres; up to ``top_n`` labels per scene, in
    (scene, rank) order. ``allowed_mask`` (H, W) bool, when given, keeps labels off other pixels.

    ``batch_size`` is scenes per wrapper call: batch_size * angles_sampled images go through the
    backbone at once, so size it to memory (paper scale, K = 64: a few scenes per GPU call).
    The K angles of each scene are drawn from ``rng``, or given as ``angle_sets`` (N, K) (see
    ``scene_angle_sets``); exactly one of the two.
    """
    depths = np.asarray(depths, dtype=np.float32)
    if depths.ndim != 3:
        raise ValueError(f"pseudo_label: depths must be (N, H, W), got shape {depths.shape}")
    if batch_size < 1:
        raise ValueError(f"pseudo_label: batch_size={batch_size} must be at least 1")
    n, height, width = depths.shape
    if allowed_mask is not None and np.asarray(allowed_mask).shape != (height, width):
        raise ValueError(f"pseudo_label: allowed_mask shape {np.asarray(allowed_mask).shape} != {(height, width)}")
    if (rng is None) == (angle_sets is None):
        raise ValueError("pseudo_label: give exactly one of rng and angle_sets")
    if angle_sets is None:
        angle_sets = sample_angle_sets(n, angles_sampled, n_angles=n_angles, rng=rng)
    angle_sets = np.asarray(angle_sets, dtype=np.int64)
    if angle_sets.shape != (n, angles_sampled):
        raise ValueError(f"pseudo_label: angle_sets shape {angle_sets.shape} != {(n, angles_sampled)}")
    if angle_sets.size and (angle_sets.min() < 0 or angle_sets.max() >= n_angles):
        raise ValueError(f"pseudo_label: angle_sets must lie in [0, {n_angles - 1}]")
    device = _model_device(model)
    banned = None if allowed_mask is None else torch.from_numpy(~np.asarray(allowed_mask, dtype=bool)).to(device)
    labels: list[PseudoLabel] = []
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for start in range(0, n, batch_size):
                stop = min(n, start + batch_size)
                depth = torch.from_numpy(np.array(depths[start:stop])).to(device)[:, None]
                angles = torch.from_numpy(angle_sets[start:stop]).to(device)
                scores = model(depth, angles, n_angles).float()
                if banned is not None:
                    scores = scores.masked_fill(banned, float("-inf"))
                log_prob = log_softmax3d(scores)
                slot, row, col, value = top_n_with_ban(scores, top_n=top_n, ban_radius_px=ban_radius_px)
                flat = (slot * height * width + row * width + col).reshape(slot.shape[0], -1)
                prob = log_prob.reshape(slot.shape[0], -1).gather(1, flat).exp()
                angle = angles.gather(1, slot)
                for b in range(stop - start):
                    for rank in range(top_n):
                        if not torch.isfinite(value[b, rank]):
                            break
                        labels.append(
                            PseudoLabel(
                                scene_index=start + b,
                                rank=rank,
                                row=int(row[b, rank]),
                                col=int(col[b, rank]),
                                angle_index=int(angle[b, rank]),
                                score=float(prob[b, rank]),
                            )
                        )
    finally:
        model.train(was_training)
    return labels


class PseudoLabelDataset(Dataset):
    """Scenes with their pseudo-labels as items of the data contract (``success`` = 1)."""

    def __init__(
        self,
        depths: np.ndarray,
        labels: Sequence[PseudoLabel],
        *,
        transform: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
    ) -> None:
        self.depths = np.asarray(depths, dtype=np.float32)
        if self.depths.ndim != 3:
            raise ValueError(f"PseudoLabelDataset: depths must be (N, H, W), got shape {self.depths.shape}")
        n, height, width = self.depths.shape
        for label in labels:
            if not (0 <= label.scene_index < n and 0 <= label.row < height and 0 <= label.col < width):
                raise ValueError(f"PseudoLabelDataset: {label} lies outside {n} scenes of {height}x{width}")
        self.labels = list(labels)
        self.transform = transform
        self.successes = np.ones(len(self.labels), dtype=np.float32)
        """Success label of every item, without loading depths (all 1 for pseudo-labels)."""

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        label = self.labels[i]
        item = {
            "depth": torch.from_numpy(self.depths[label.scene_index].copy())[None],
            "row": torch.tensor(label.row, dtype=torch.int64),
            "col": torch.tensor(label.col, dtype=torch.int64),
            "angle_index": torch.tensor(label.angle_index, dtype=torch.int64),
            "success": torch.tensor(1.0, dtype=torch.float32),
        }
        return self.transform(item) if self.transform is not None else item


def stack_depths(dataset: Dataset) -> np.ndarray:
    """The (N, H, W) depth arrays of a data-contract dataset, in item order (for ``pseudo_label``)."""
    return np.stack([dataset[i]["depth"][0].numpy() for i in range(len(dataset))]).astype(np.float32)
