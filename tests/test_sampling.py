"""One item per group per epoch: how a top-n student sees its labels as the released code trains it."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from grasping.learning.config import TrainConfig
from grasping.learning.loop import fit
from grasping.learning.sampling import OnePerGroup

GROUPS = ["s0", "s0", "s1", "s2", "s2", "s2", "s3"]


def test_an_epoch_draws_each_group_once_and_only_its_own_members():
    sampler = OnePerGroup(GROUPS, generator=torch.Generator().manual_seed(0))
    assert len(sampler) == 4
    for _ in range(20):
        drawn = list(sampler)
        assert sorted(GROUPS[i] for i in drawn) == ["s0", "s1", "s2", "s3"]
    # over many epochs every member of a group turns up, roughly equally
    seen = Counter(i for _ in range(600) for i in sampler)
    assert set(seen) == set(range(len(GROUPS)))
    assert all(abs(seen[i] - 200) < 45 for i in (3, 4, 5)), seen


def test_weights_decide_within_a_group_and_a_zero_group_falls_back_to_uniform():
    weights = [0.0, 1.0, 5.0, 0.0, 0.0, 0.0, 2.0]
    sampler = OnePerGroup(GROUPS, generator=torch.Generator().manual_seed(1), weights=weights)
    seen = Counter(i for _ in range(300) for i in sampler)
    assert seen[0] == 0 and seen[1] == 300  # s0: only item 1 has weight
    assert {3, 4, 5} <= set(seen)  # s2: all weights zero, drawn uniformly rather than dropped
    with pytest.raises(ValueError, match="weights must be finite and non-negative"):
        OnePerGroup(GROUPS, generator=torch.Generator(), weights=[1, 1, 1, 1, 1, 1, -1])
    with pytest.raises(ValueError, match="3 weights for 7 items"):
        OnePerGroup(GROUPS, generator=torch.Generator(), weights=[1, 1, 1])


def test_the_same_generator_seed_draws_the_same_epoch():
    a = list(OnePerGroup(GROUPS, generator=torch.Generator().manual_seed(7)))
    b = list(OnePerGroup(GROUPS, generator=torch.Generator().manual_seed(7)))
    assert a == b


class _Items(Dataset):
    def __init__(self, n: int) -> None:
        self.x = torch.linspace(0, 1, n).reshape(n, 1)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"depth": self.x[i], "index": torch.tensor(i)}


def test_fit_with_groups_takes_one_item_per_group_per_epoch(tmp_path):
    """Three labels for each of 8 scenes: an epoch is 8 items, not 24, so every n trains as long."""
    groups = np.repeat([f"scene{k}" for k in range(8)], 3)
    seen: list[list[int]] = []

    def loss_fn(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        seen.append(batch["index"].tolist())
        return model(batch["depth"]).pow(2).mean()

    config = TrainConfig(epochs=2, batch_size=4, device="cpu")
    history = fit(
        nn.Linear(1, 1),
        _Items(24),
        loss_fn=loss_fn,
        config=config,
        seed=0,
        checkpoint_dir=None,
        progress=False,
        groups=groups,
    )
    assert len(history) == 2 and len(seen) == 4  # 2 epochs x 8 items / batch of 4
    for epoch in (seen[:2], seen[2:]):
        items = [i for batch in epoch for i in batch]
        assert sorted(groups[i] for i in items) == sorted(set(groups))
    with pytest.raises(ValueError, match="fit: 5 groups for 24 training items"):
        fit(
            nn.Linear(1, 1),
            _Items(24),
            loss_fn=loss_fn,
            config=config,
            seed=0,
            checkpoint_dir=None,
            progress=False,
            groups=groups[:5],
        )
