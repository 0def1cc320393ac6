"""The paper's evaluation protocol: the grasp-success proxy and the other logged metrics.

Proxy success rate: for each validation scene, take the model's argmax over (row, col) at the angle of
the scene's label (the human one; for a student also, the paper's protocol, the one its teacher chose:
``grasping.learning.training`` judges a student both ways), and count a success when the affordance
proxy's sigmoid there exceeds 0.5. The paper reports its exponential moving average over
the epochs with alpha = 0.8. Also: the entropy of the model's map at that angle (the student's is much
lower), and the top-5 rates (five grasps taken with the top-n ban; the released code's
``top-5-success-rate`` is the share of proxy hits among the five, ``top-5-max-rate`` whether any hits).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from grasping.learning.proxy import logits_at_angle
from grasping.learning.pseudo_labels import top_n_with_ban
from grasping.stats import wilson_interval


def ema(values: Sequence[float], alpha: float = 0.8) -> list[float]:
    """Exponential moving average ``e_t = alpha * e_{t-1} + (1 - alpha) * v_t``, ``e_0 = v_0``: alpha is
    the weight of the past, as in the smoothing of the training dashboards the authors used."""
    if not 0 <= alpha < 1:
        raise ValueError(f"ema: alpha={alpha} must be in [0, 1)")
    out: list[float] = []
    for v in values:
        out.append(float(v) if not out else alpha * out[-1] + (1 - alpha) * float(v))
    return out


def map_entropy(scores: Tensor) -> Tensor:
    """Entropy in nats of the softmax of each sample's scores over all its non-batch dimensions."""
    flat = scores.reshape(scores.shape[0], -1).float()
    log_p = torch.log_softmax(flat, 1)
    return -(log_p.exp() * log_p).nan_to_num().sum(1)


def evaluate_with_proxy(
    model: nn.Module,
    proxy: nn.Module,
    dataset: Dataset,
    *,
    batch_size: int,
    ban_radius_px: int,
    n_angles: int = 64,
    top_k: int = 5,
    allowed_mask: np.ndarray | None = None,
) -> dict[str, float]:
    """Proxy success rate (with its 95% Wilson interval), entropy and top-k rates of ``model`` on
    ``dataset`` (data-contract items; only depth and angle_index are used)."""
    device = next(model.parameters()).device
    banned = None if allowed_mask is None else torch.from_numpy(~np.asarray(allowed_mask, dtype=bool)).to(device)
    hits, top_hits, top_any, entropies, count = 0, 0, 0, [], 0
    modes = (model.training, proxy.training)
    model.eval()
    proxy.eval()
    try:
        with torch.inference_mode():
            for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
                depth, angle = batch["depth"].to(device), batch["angle_index"].to(device)
                scores = logits_at_angle(model, depth, angle, n_angles=n_angles).float()
                if banned is not None:
                    scores = scores.masked_fill(banned, float("-inf"))
                entropies.append(map_entropy(scores).cpu())
                _, row, col, value = top_n_with_ban(scores[:, None], top_n=top_k, ban_radius_px=ban_radius_px)
                affordance = torch.sigmoid(logits_at_angle(proxy, depth, angle, n_angles=n_angles).float())
                b = torch.arange(depth.shape[0], device=device)[:, None]
                success = (affordance[b, row, col] > 0.5) & torch.isfinite(value)
                hits += int(success[:, 0].sum())
                top_hits += int(success.sum())
                top_any += int(success.any(1).sum())
                count += depth.shape[0]
    finally:
        model.train(modes[0])
        proxy.train(modes[1])
    if count == 0:
        raise ValueError("evaluate_with_proxy: empty dataset")
    low, high = wilson_interval(hits, count)
    return {
        "proxy_success_rate": hits / count,
        "proxy_success_ci_low": low,
        "proxy_success_ci_high": high,
        "proxy_successes": float(hits),
        "n_scenes": float(count),
        "entropy": float(torch.cat(entropies).mean()),
        f"top{top_k}_rate": top_hits / (top_k * count),
        f"top{top_k}_any_rate": top_any / count,
    }
