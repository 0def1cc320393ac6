"""How an epoch draws its training items: every item once (shuffled), weighted resampling, or one item
per group.

One per group is how the authors' released code trains a top-n student: at every step each scene in
the batch contributes one of its N teacher labels (n drawn in 1 ... N, the n-th best), so an epoch is
one pass over the scenes whatever N is, and a larger N changes which labels the student sees, not how
long it trains. Within a group the draw is uniform, or in proportion to per-item weights (the teacher's
score of each label, the paper's open question).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Sampler


class OnePerGroup(Sampler[int]):
    """Per epoch: the groups in random order, one member of each, drawn by ``weights`` within its group
    (uniformly without them). ``groups[i]`` is item ``i``'s group (any hashable label, e.g. a scene id)."""

    def __init__(
        self,
        groups: Sequence[object] | np.ndarray,
        *,
        generator: torch.Generator,
        weights: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        if len(groups) == 0:
            raise ValueError("OnePerGroup: no items")
        _, inverse = np.unique(np.asarray(groups, dtype=object).astype(str), return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        bounds = np.flatnonzero(np.diff(inverse[order])) + 1
        members = np.split(order, bounds)
        self._members = [torch.as_tensor(m, dtype=torch.long) for m in members]
        self._weights: list[torch.Tensor] | None = None
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if len(w) != len(groups):
                raise ValueError(f"OnePerGroup: {len(w)} weights for {len(groups)} items")
            if not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError("OnePerGroup: weights must be finite and non-negative")
            # a group whose weights are all zero falls back to a uniform draw rather than vanishing
            self._weights = [torch.as_tensor(w[m] if w[m].sum() > 0 else np.ones(len(m))) for m in members]
        self.generator = generator

    def __len__(self) -> int:
        return len(self._members)

    def __iter__(self) -> Iterator[int]:
        for g in torch.randperm(len(self._members), generator=self.generator).tolist():
            members = self._members[g]
            if self._weights is None:
                k = int(torch.randint(len(members), (1,), generator=self.generator))
            else:
                k = int(torch.multinomial(self._weights[g], 1, generator=self.generator))
            yield int(members[k])
