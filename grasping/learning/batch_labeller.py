"""Algorithm 2's labelling as a callable over batches of dataset rows, for Ray Data and in-process alike.

``TeacherBatchLabeller`` takes a batch of rows of the on-disk dataset (columns ``scene_id`` and
``depth`` as written by ``grasping.data.format``) and returns one row per pseudo-label. It is the class a
labelling step hands to ``ctx.map_batches`` (on the platform, Ray Data's ``map_batches`` over the
dataset's Parquet shards), so that a large unlabelled set is labelled by a pool of workers, each
building the labeller once; ``label_dataset_inline`` runs the same callable over the same row batches
in this process. Angles are drawn per scene from ``(seed, scene id)``, so
both paths give identical labels whatever the batch boundaries. One call labels several angle counts K
at once (one teacher pass at the largest); ``select_labels`` takes one K and n out of the result.
Nothing here imports ray.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from grasping.data.reader import iter_row_batches
from grasping.learning.persist import load_model
from grasping.learning.pseudo_labels import PseudoLabel, pseudo_label_sets, scene_angle_orders

INPUT_COLUMNS = ("scene_id", "depth")
"""The dataset columns the labeller reads."""
LABEL_COLUMNS = ("scene_id", "angles_sampled", "rank", "row", "col", "angle_index", "score")
"""The columns of its output, one row per pseudo-label (of one angle count K)."""


class TeacherBatchLabeller:
    """Loads the teacher once per worker, then labels every batch of dataset rows it is given."""

    def __init__(
        self,
        *,
        model_path: str,
        height: int,
        width: int,
        angle_counts: list[int],
        top_n: int,
        n_angles: int,
        ban_radius_px: int,
        seed: int,
        batch_size: int,
        chunk_size: int | None = None,
        scene_ids: Iterable[str] | None = None,
        allowed_mask: list[list[bool]] | np.ndarray | None = None,
        threads: int = 1,
    ) -> None:
        # One thread per worker: a pool of labellers on a small machine must not oversubscribe it.
        torch.set_num_threads(max(1, int(threads)))
        self.model = load_model(model_path)
        self.shape = (int(height), int(width))
        self.angle_counts = sorted({int(k) for k in angle_counts})
        self.top_n, self.n_angles = int(top_n), int(n_angles)
        self.ban_radius_px, self.seed, self.batch_size = int(ban_radius_px), int(seed), int(batch_size)
        self.chunk_size = None if chunk_size is None else int(chunk_size)
        self.scene_ids = None if scene_ids is None else frozenset(str(s) for s in scene_ids)
        self.allowed_mask = None if allowed_mask is None else np.asarray(allowed_mask, dtype=bool)

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
        ids = [str(s) for s in batch["scene_id"]]
        keep = [i for i, s in enumerate(ids) if self.scene_ids is None or s in self.scene_ids]
        if not keep:
            return {name: np.array([], dtype=object if name == "scene_id" else np.float64) for name in LABEL_COLUMNS}
        h, w = self.shape
        depths = np.stack([np.frombuffer(batch["depth"][i], dtype="<f4").reshape(h, w) for i in keep])
        kept_ids = [ids[i] for i in keep]
        orders = scene_angle_orders(kept_ids, self.angle_counts[-1], n_angles=self.n_angles, seed=self.seed)
        sets = pseudo_label_sets(
            self.model,
            depths,
            angle_orders=orders,
            angle_counts=self.angle_counts,
            top_n=self.top_n,
            n_angles=self.n_angles,
            ban_radius_px=self.ban_radius_px,
            batch_size=self.batch_size,
            chunk_size=self.chunk_size,
            allowed_mask=self.allowed_mask,
        )
        return concat_columns([labels_to_columns(labels, kept_ids, angles_sampled=k) for k, labels in sets.items()])


def labels_to_columns(labels: list[PseudoLabel], scene_ids: list[str], *, angles_sampled: int) -> dict[str, np.ndarray]:
    """Pseudo-labels as columns, the scene named by id rather than by its index in one batch."""
    return {
        "scene_id": np.array([scene_ids[label.scene_index] for label in labels], dtype=object),
        "angles_sampled": np.full(len(labels), angles_sampled, dtype=np.int64),
        "rank": np.array([label.rank for label in labels], dtype=np.int64),
        "row": np.array([label.row for label in labels], dtype=np.int64),
        "col": np.array([label.col for label in labels], dtype=np.int64),
        "angle_index": np.array([label.angle_index for label in labels], dtype=np.int64),
        "score": np.array([label.score for label in labels], dtype=np.float64),
    }


def label_dataset_inline(
    dataset_dir: Path, *, rows_per_batch: int = 64, **labeller: Any
) -> list[dict[str, np.ndarray]]:
    """The labeller over every row batch of ``dataset_dir`` in this process (one column dict per batch)."""
    fn = TeacherBatchLabeller(**labeller)
    return [
        fn(batch)
        for batch in iter_row_batches(Path(dataset_dir), columns=list(INPUT_COLUMNS), rows_per_batch=rows_per_batch)
    ]


def concat_columns(parts: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Label columns of several batches as one set of columns, sorted by (K, scene id, rank) so that the
    result does not depend on the order in which workers returned their batches."""
    if not parts:
        return {name: np.array([]) for name in LABEL_COLUMNS}
    cols = {name: np.concatenate([np.asarray(p[name]) for p in parts]) for name in LABEL_COLUMNS}
    order = np.lexsort(
        (cols["rank"].astype(np.int64), cols["scene_id"].astype(str), cols["angles_sampled"].astype(np.int64))
    )
    return {name: values[order] for name, values in cols.items()}


def select_labels(cols: Mapping[str, np.ndarray], *, angles_sampled: int, top_n: int) -> dict[str, np.ndarray]:
    """The labels of one angle count K and the first ``top_n`` ranks, in (scene id, rank) order."""
    keep = (np.asarray(cols["angles_sampled"]).astype(np.int64) == int(angles_sampled)) & (
        np.asarray(cols["rank"]).astype(np.int64) < int(top_n)
    )
    return {name: np.asarray(values)[keep] for name, values in cols.items()}
