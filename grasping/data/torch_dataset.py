"""GraspDataset: a GraspTable as a torch Dataset of augmented, labelled heightmaps.

Each item's randomness comes from ``(seed, epoch, index)`` alone, so an item is the same whichever worker
loads it and in whatever order; ``set_epoch`` gives a new draw each epoch. With a DataLoader, call
``set_epoch`` before iterating (non-persistent workers copy the dataset when an epoch's iteration starts).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from grasping.data.augment import AugmentConfig, augment
from grasping.data.table import GraspTable
from grasping.geometry import AngleGrid


class GraspDataset(torch.utils.data.Dataset):
    """Items: ``depth`` float32 (1, H, W) metres (not normalised), ``row``/``col``/``angle_index`` int64
    scalars (angle on the ``n_angles`` grid), ``success`` float32 scalar."""

    def __init__(self, table: GraspTable, *, n_angles: int = 64, augment: AugmentConfig | None, seed: int) -> None:
        if not isinstance(table, GraspTable):
            raise TypeError(f"GraspDataset: table must be a GraspTable, got {type(table).__name__}")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"GraspDataset: seed={seed!r}: must be a non-negative integer")
        if augment is not None and not isinstance(augment, AugmentConfig):
            raise TypeError(f"GraspDataset: augment must be an AugmentConfig or None, got {type(augment).__name__}")
        self.table = table
        self.grid = AngleGrid(int(n_angles))
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        # Labels on the output grid, computed once (the released loader's rescale rule).
        self._angles = np.array(
            [self.grid.rescale_from(int(k), table.n_angles) for k in table.angle_index], dtype=np.int64
        )

    @property
    def n_angles(self) -> int:
        return self.grid.n

    @property
    def successes(self) -> np.ndarray:
        """Every item's success label (0/1 float32) without loading depths (balanced sampling reads it)."""
        return self.table.success.astype(np.float32)

    def set_epoch(self, epoch: int) -> None:
        if not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"GraspDataset.set_epoch: epoch={epoch!r}: must be a non-negative integer")
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.table)

    def rng(self, index: int) -> np.random.Generator:
        """The generator that item ``index`` uses in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        i = range(len(self))[index]
        t = self.table
        depth = t.depth[i]
        row, col, angle = int(t.row[i]), int(t.col[i]), int(self._angles[i])
        if self.augment is not None:
            depth, row, col, angle = augment(
                depth, row, col, angle, self.n_angles, config=self.augment, rng=self.rng(i)
            )
        else:
            depth = depth.copy()  # the table's arrays are read-only and shared
        return {
            "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)).unsqueeze(0),
            "row": torch.tensor(row, dtype=torch.int64),
            "col": torch.tensor(col, dtype=torch.int64),
            "angle_index": torch.tensor(angle, dtype=torch.int64),
            "success": torch.tensor(float(t.success[i]), dtype=torch.float32),
        }

    def describe(self) -> dict[str, Any]:
        """Plain facts for logging."""
        return {
            "rows": len(self),
            "n_angles": self.n_angles,
            "table_n_angles": self.table.n_angles,
            "augment": None if self.augment is None else self.augment.as_dict(),
            "seed": self.seed,
            "epoch": self.epoch,
        }
