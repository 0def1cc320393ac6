"""Seeded train/validation/test splits by scene, and label-fraction subsets.

A split never puts two attempts of one scene on different sides. It depends only on the set of scene ids and
the seed, not on the order of rows, so a table reread from disk or rebuilt in another order splits the same.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from grasping.data.table import GraspTable

# Distinct streams for the two kinds of draw, so a split and a subset drawn with the same seed are unrelated.
_SPLIT_STREAM = 0x5C11
_SUBSET_STREAM = 0x1ABE


def _scene_counts(fractions: Mapping[str, float], n_scenes: int) -> dict[str, int]:
    """Scenes per split by largest remainder; every split with a positive fraction gets at least one."""
    names = list(fractions)
    exact = [fractions[k] * n_scenes for k in names]
    counts = [math.floor(x) for x in exact]
    order = sorted(range(len(names)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[: n_scenes - sum(counts)]:
        counts[i] += 1
    for i, name in enumerate(names):
        if fractions[name] > 0 and counts[i] == 0:
            donor = max(range(len(names)), key=lambda j: (counts[j], -j))
            counts[donor] -= 1
            counts[i] += 1
    return dict(zip(names, counts))


def split_by_scene(
    table: GraspTable, *, fractions: Mapping[str, float], seed: int, group_of: Callable[[str], str] | None = None
) -> dict[str, GraspTable]:
    """Split ``table`` into named parts holding ``fractions`` of its scenes (e.g. {"train": 0.8, "val": 0.2}).

    ``group_of`` maps a scene id to a coarser group kept whole (the picks of one bin-clearing epoch look
    alike, so splitting by epoch keeps near-duplicates out of validation); fractions are then of groups.

    Fractions are of scenes, not attempts; they must be non-negative and sum to 1. Rows keep their order
    within each part. Raises when there are fewer scenes than splits with a positive fraction.
    """
    if not fractions:
        raise ValueError("split_by_scene: fractions is empty; give e.g. {'train': 0.8, 'val': 0.2}")
    for name, f in fractions.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"split_by_scene: split name {name!r}: must be a non-empty string")
        if not (isinstance(f, (int, float)) and 0 <= f <= 1):
            raise ValueError(f"split_by_scene: fractions[{name!r}]={f!r}: must be a number in [0, 1]")
    total = sum(fractions.values())
    if abs(total - 1) > 1e-6:
        raise ValueError(f"split_by_scene: fractions sum to {total:.6g}, must sum to 1")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"split_by_scene: seed={seed!r}: must be a non-negative integer")
    keys = table.scene_id.astype(str)
    if group_of is not None:
        keys = np.array([group_of(k) for k in keys], dtype=str)
    scenes = np.unique(keys)
    positive = sum(1 for f in fractions.values() if f > 0)
    if len(scenes) < positive:
        raise ValueError(
            f"split_by_scene: the table has {len(scenes)} scene(s), fewer than the {positive} splits "
            "with a positive fraction"
        )
    order = np.random.default_rng([int(seed), _SPLIT_STREAM]).permutation(len(scenes))
    counts = _scene_counts(fractions, len(scenes))
    part_of_scene = np.empty(len(scenes), dtype=np.int64)
    start = 0
    for part, name in enumerate(fractions):
        part_of_scene[order[start : start + counts[name]]] = part
        start += counts[name]
    row_part = part_of_scene[np.searchsorted(scenes, keys)]
    return {name: table.subset(row_part == part) for part, name in enumerate(fractions)}


def label_subset(table: GraspTable, fraction: float, seed: int) -> GraspTable:
    """A random ``fraction`` of the table's attempts (at least one), rows in their original order.

    Subsets are nested: with one seed, the subset for a smaller fraction lies inside the one for a larger
    fraction, so a label-fraction ablation adds labels rather than redrawing them.
    """
    if not (isinstance(fraction, (int, float)) and 0 < fraction <= 1):
        raise ValueError(f"label_subset: fraction={fraction!r}: must be in (0, 1]")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"label_subset: seed={seed!r}: must be a non-negative integer")
    if len(table) == 0:
        raise ValueError("label_subset: the table is empty")
    n = max(1, round(fraction * len(table)))
    order = np.random.default_rng([int(seed), _SUBSET_STREAM]).permutation(len(table))
    return table.subset(np.sort(order[:n]))
