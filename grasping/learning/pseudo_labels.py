"""Algorithm 2's labelling step: the teacher's argmax grasps on unlabelled scenes, as batched inference.

For each scene, ``angles_sampled`` (K) distinct indices are drawn uniformly from the ``n_angles`` grid
(the paper's ablation: K = 1 ... 64), the teacher scores them in one wrapper call per batch, and the
argmax over (angle, row, col) is the label. With ``top_n`` > 1 a (2r+1) x (2r+1) window around each
chosen pixel is banned across all angles and the next argmax taken, n times. A scene's K angles are
the first K of one draw, and top-n picks are greedy, so one pass at the largest K and n gives the
labels of every smaller K and n (``pseudo_label_sets``): the angles and top-n studies share it.

The released code drew these labels online at every training step (``grasping.learning.online_labels``
does that for ``train_student_online``); here they are drawn once, before the student trains, so that a
study can store, inspect and reuse them (augmentation then turns the label with the scene, as for human
labels). Each label's ``score`` is its Softmax3D probability over the K sampled maps, the teacher's
confidence in it.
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


def scene_angle_orders(scene_ids: Sequence[str], k: int, *, n_angles: int, seed: int) -> np.ndarray:
    """(n_scenes, k): the first k of a permutation of the grid drawn per scene from ``(seed, scene id)``,
    in drawn order. The same scene gets the same angles however the scenes are batched or spread over
    workers (in-process and Ray Data agree), and its K-angle set for any K < k is the first K of them:
    one teacher pass at the largest K labels every smaller K (``pseudo_label_sets``)."""
    if not 1 <= k <= n_angles:
        raise ValueError(f"angles_sampled={k}: must be in [1, {n_angles}]")
    out = np.empty((len(scene_ids), k), dtype=np.int64)
    for i, scene in enumerate(scene_ids):
        rng = np.random.default_rng([int(seed), zlib.crc32(str(scene).encode())])
        out[i] = rng.permutation(n_angles)[:k]
    return out


def scene_angle_sets(scene_ids: Sequence[str], k: int, *, n_angles: int, seed: int) -> np.ndarray:
    """(n_scenes, k) the scenes' K-angle sets of ``scene_angle_orders``, ascending."""
    return np.sort(scene_angle_orders(scene_ids, k, n_angles=n_angles, seed=seed), axis=1)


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
    chunk_size: int | None = None,
    allowed_mask: np.ndarray | None = None,
    angle_sets: np.ndarray | None = None,
) -> list[PseudoLabel]:
    """Teacher labels for scenes ``depths`` (N, H, W) metres; up to ``top_n`` labels per scene, in
    (scene, rank) order. ``allowed_mask`` (H, W) bool, when given, keeps labels off other pixels.

    The K angles of each scene are drawn from ``rng``, or given as ``angle_sets`` (N, K) (see
    ``scene_angle_sets``); exactly one of the two. ``batch_size`` and ``chunk_size`` as for
    ``pseudo_label_sets``.
    """
    if (rng is None) == (angle_sets is None):
        raise ValueError("pseudo_label: give exactly one of rng and angle_sets")
    if angle_sets is None:
        angle_sets = sample_angle_sets(len(depths), angles_sampled, n_angles=n_angles, rng=rng)
    angle_sets = np.asarray(angle_sets, dtype=np.int64)
    if angle_sets.shape != (len(depths), angles_sampled):
        raise ValueError(f"pseudo_label: angle_sets shape {angle_sets.shape} != {(len(depths), angles_sampled)}")
    return pseudo_label_sets(
        model,
        depths,
        angle_orders=angle_sets,
        angle_counts=[angles_sampled],
        top_n=top_n,
        n_angles=n_angles,
        ban_radius_px=ban_radius_px,
        batch_size=batch_size,
        chunk_size=chunk_size,
        allowed_mask=allowed_mask,
    )[angles_sampled]


def pseudo_label_sets(
    model: nn.Module,
    depths: np.ndarray,
    *,
    angle_orders: np.ndarray,
    angle_counts: Sequence[int],
    top_n: int,
    n_angles: int = 64,
    ban_radius_px: int,
    batch_size: int,
    chunk_size: int | None = None,
    allowed_mask: np.ndarray | None = None,
) -> dict[int, list[PseudoLabel]]:
    """The labels of every K in ``angle_counts`` from one teacher pass: scene i's K-angle set is
    ``angle_orders[i, :K]`` (see ``scene_angle_orders``), so the teacher scores the largest K's angles
    once and each K takes its argmax (and bans) over the first K maps. Top-n picks are greedy, so the
    labels of any n' < ``top_n`` are each scene's first n'. Returns K -> labels in (scene, rank) order.

    ``batch_size`` is scenes per wrapper call; ``chunk_size`` caps the images per backbone call
    (batch_size x K images otherwise: on a CPU, 16 scenes x 64 angles in one call took 1.7x as long as
    in 64-image calls, see benchmarks/labelling.py).
    """
    depths = np.asarray(depths, dtype=np.float32)
    if depths.ndim != 3:
        raise ValueError(f"pseudo_label: depths must be (N, H, W), got shape {depths.shape}")
    if batch_size < 1:
        raise ValueError(f"pseudo_label: batch_size={batch_size} must be at least 1")
    counts = sorted({int(k) for k in angle_counts})
    if not counts:
        raise ValueError("pseudo_label: angle_counts is empty")
    n, height, width = depths.shape
    orders = np.asarray(angle_orders, dtype=np.int64)
    k_max = counts[-1]
    if counts[0] < 1 or orders.shape != (n, k_max):
        raise ValueError(
            f"pseudo_label: angle_orders shape {orders.shape} must be {(n, k_max)} for "
            f"angle counts {counts} (each at least 1)"
        )
    if orders.size and (orders.min() < 0 or orders.max() >= n_angles):
        raise ValueError(f"pseudo_label: angle_orders must lie in [0, {n_angles - 1}]")
    if allowed_mask is not None and np.asarray(allowed_mask).shape != (height, width):
        raise ValueError(f"pseudo_label: allowed_mask shape {np.asarray(allowed_mask).shape} != {(height, width)}")
    device = _model_device(model)
    banned = None if allowed_mask is None else torch.from_numpy(~np.asarray(allowed_mask, dtype=bool)).to(device)
    labels: dict[int, list[PseudoLabel]] = {k: [] for k in counts}
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for start in range(0, n, batch_size):
                stop = min(n, start + batch_size)
                depth = torch.from_numpy(np.array(depths[start:stop])).to(device)[:, None]
                angles = torch.from_numpy(orders[start:stop]).to(device)
                scores = model(depth, angles, n_angles, chunk_size=chunk_size).float()
                if banned is not None:
                    scores = scores.masked_fill(banned, float("-inf"))
                for k in counts:
                    labels[k].extend(
                        _top_labels(
                            scores[:, :k], angles[:, :k], first_scene=start, top_n=top_n, ban_radius_px=ban_radius_px
                        )
                    )
    finally:
        model.train(was_training)
    return labels


def _top_labels(
    scores: Tensor, angles: Tensor, *, first_scene: int, top_n: int, ban_radius_px: int
) -> list[PseudoLabel]:
    """Top-n labels of a batch of (B, K, H, W) maps whose slots are the grid angles ``angles`` (B, K)."""
    _, _, height, width = scores.shape
    log_prob = log_softmax3d(scores)
    slot, row, col, value = top_n_with_ban(scores, top_n=top_n, ban_radius_px=ban_radius_px)
    flat = (slot * height * width + row * width + col).reshape(slot.shape[0], -1)
    prob = log_prob.reshape(slot.shape[0], -1).gather(1, flat).exp()
    angle = angles.gather(1, slot)
    out = []
    for b in range(scores.shape[0]):
        for rank in range(top_n):
            if not torch.isfinite(value[b, rank]):
                break
            out.append(
                PseudoLabel(
                    scene_index=first_scene + b,
                    rank=rank,
                    row=int(row[b, rank]),
                    col=int(col[b, rank]),
                    angle_index=int(angle[b, rank]),
                    score=float(prob[b, rank]),
                )
            )
    return out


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
