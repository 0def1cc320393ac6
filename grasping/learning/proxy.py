"""Algorithm 3: the affordance network, a per-pixel success probability used as the grasp-success proxy.

One angle per sample (the executed one), no Softmax3D: the logit at the executed pixel goes through
BCE-with-logits against the pick's outcome. Training resamples attempts so that successes and failures
are drawn equally often (the released code: fixed weights 1/0.7 and 1/0.3 for its 70% success share;
here the weights come from the data's own share, which gives the same 50/50 draw for any share).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from grasping.learning.config import TrainConfig


def logits_at_angle(model: nn.Module, depth: Tensor, angle_index: Tensor, *, n_angles: int = 64) -> Tensor:
    """The model's raw (B, H, W) map at each sample's one angle."""
    return model(depth, angle_index.long().reshape(-1, 1), n_angles)[:, 0]


def pick_pixels(maps: Tensor, row: Tensor, col: Tensor) -> Tensor:
    """``maps[b, row[b], col[b]]`` for (B, H, W) maps."""
    return maps[torch.arange(maps.shape[0], device=maps.device), row.long(), col.long()]


@dataclass(frozen=True)
class ProxyLoss:
    """BCE with logits at the executed grasp (algorithm 3)."""

    n_angles: int = 64
    """Angle grid of the labels and of the model."""

    @classmethod
    def from_config(cls, config: TrainConfig) -> ProxyLoss:
        return cls(n_angles=config.n_angles)

    def __call__(self, model: nn.Module, batch: dict[str, Tensor]) -> Tensor:
        maps = logits_at_angle(model, batch["depth"], batch["angle_index"], n_angles=self.n_angles)
        logit = pick_pixels(maps, batch["row"], batch["col"])
        return F.binary_cross_entropy_with_logits(logit, batch["success"].to(logit.dtype))


def success_labels(dataset: Dataset) -> np.ndarray:
    """Every item's success label (0/1 float), from ``dataset.successes`` when the dataset has it
    (no depth loading), else by reading every item."""
    labels = getattr(dataset, "successes", None)
    if labels is None:
        labels = [float(dataset[i]["success"]) for i in range(len(dataset))]
    labels = np.asarray(labels, dtype=np.float32).reshape(-1)
    if len(labels) != len(dataset):
        raise ValueError(f"success_labels: {len(labels)} labels for a dataset of {len(dataset)} items")
    return labels


def balanced_weights(successes: np.ndarray) -> np.ndarray:
    """Sampling weights that draw successes and failures equally often: 1/p and 1/(1-p) for a success
    share p. With only one class present there is nothing to balance: uniform weights."""
    y = np.asarray(successes, dtype=np.float64).reshape(-1) > 0.5
    if y.size == 0:
        raise ValueError("balanced_weights: no labels")
    p = y.mean()
    if p in (0.0, 1.0):
        return np.ones(y.size)
    return np.where(y, 1.0 / p, 1.0 / (1.0 - p))


def predict_at_labels(
    model: nn.Module, dataset: Dataset, *, batch_size: int, n_angles: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """Sigmoid of the model's logit at every item's labelled grasp, and the items' success labels."""
    device = next(model.parameters()).device
    probs, labels = [], []
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
                maps = logits_at_angle(
                    model, batch["depth"].to(device), batch["angle_index"].to(device), n_angles=n_angles
                )
                probs.append(torch.sigmoid(pick_pixels(maps, batch["row"].to(device), batch["col"].to(device))).cpu())
                labels.append(batch["success"].float())
    finally:
        model.train(was_training)
    return torch.cat(probs).numpy(), torch.cat(labels).numpy()


def balanced_accuracy_from(probs: np.ndarray, labels: np.ndarray, *, threshold: float = 0.5) -> float:
    """Mean of the recalls of the classes present (sklearn's definition); the paper: 80% for its proxy."""
    predicted = np.asarray(probs) > threshold
    actual = np.asarray(labels) > 0.5
    recalls = [float((predicted[actual == cls] == cls).mean()) for cls in (False, True) if (actual == cls).any()]
    if not recalls:
        raise ValueError("balanced_accuracy: no labels")
    return float(np.mean(recalls))


def ranking_auc(probs: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: the chance that a random success scores above a random failure (ties count
    half), by the Mann-Whitney rank sum. Threshold-free: where it is low, no threshold gives a high balanced
    accuracy. NaN when only one class is present."""
    probs = np.asarray(probs, np.float64)
    actual = np.asarray(labels) > 0.5
    n_pos, n_neg = int(actual.sum()), int((~actual).sum())
    if not n_pos or not n_neg:
        return float("nan")
    # each distinct value's rank is the mean of the 1-based ranks its ties occupy
    _, inverse, counts = np.unique(probs, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2)[inverse]
    return float((ranks[actual].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def balanced_accuracy(model: nn.Module, dataset: Dataset, *, batch_size: int, n_angles: int = 64) -> float:
    """Balanced accuracy of the proxy (sigmoid > 0.5) at the labelled grasps of ``dataset``."""
    probs, labels = predict_at_labels(model, dataset, batch_size=batch_size, n_angles=n_angles)
    return balanced_accuracy_from(probs, labels)
