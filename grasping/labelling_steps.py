"""The labelling steps: a teacher's pseudo-labels on every training scene (``pseudo_label``: K sampled
angles, the top n grasps, ban windows), or one pass at the largest of several angle counts, up to
``top_n`` grasps (``label_sets``; the angles and top-n studies label at 1 ... 64 angles, top-4), from
which each study's sets are taken (``select_pseudo_labels``: a scene's K angles are the first K of one
draw, and greedy top-n holds every smaller n). Large passes run on Ray Data (``ctx.map_batches``).
Study files name them as ``grasping.studies:...`` (re-exported there).
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from annotated_types import MinLen

from grasping.context import StepContext
from grasping.data import GraspTable, write_dataset
from grasping.learning.batch_labeller import (
    INPUT_COLUMNS,
    TeacherBatchLabeller,
    concat_columns,
    label_dataset_inline,
    select_labels,
)
from grasping.presets import Scale
from grasping.step_base import MODEL_FILE, Count, begin as _begin, derived_seed as _seed, inputs, reads
from grasping.step_data import (
    LABEL_CHUNK_IMAGES,
    LABEL_SCORES,
    LABEL_SETS,
    RAY_DATA_MIN_SCENES,
    Engine,
    dataset_and_splits,
    split_part,
)

PSEUDO_LABELS_ROLE = "pseudo_labels"
"""The role a set of pseudo-labels declares in its result (``ablations.stepresult``), for readers of runs."""
LABEL_SETS_ROLE = "label_sets"
"""The role of one labelling pass at every angle count, from which the sets are selected."""


@inputs("data", "teacher")
@reads("sim", "grasp_train", "n_angles")
def pseudo_label(
    ctx: StepContext, *, angles_sampled: Count = 16, top_n: Count = 1, engine: Engine = "auto"
) -> dict[str, Any]:
    """Algorithm 2, first half: the teacher labels every training scene (labelled and unlabelled alike)
    with its argmax over ``angles_sampled`` angles of the 64 grid, ``top_n`` grasps per scene.

    ``engine``: ``inline`` labels in this trial's process; ``ray_data`` streams the dataset's Parquet
    shards through a pool of labelling workers (``ctx.map_batches``, Ray Data on the platform);
    ``auto`` takes Ray Data for sets of at least ``RAY_DATA_MIN_SCENES`` scenes. Both give the same labels:
    each scene's angles are drawn from (seed, scene id)."""
    scale = _begin(ctx)
    cols, scenes, used = _label_pass(ctx, scale, angle_counts=[angles_sampled], top_n=top_n, engine=engine)
    return {**write_pseudo_labels(ctx, scale, scenes, cols), "engine": used}


@inputs("data", "teacher")
@reads("sim", "grasp_train", "n_angles")
def label_sets(
    ctx: StepContext, *, angle_counts: Annotated[list[Count], MinLen(1)], top_n: Count = 1, engine: Engine = "auto"
) -> dict[str, Any]:
    """``pseudo_label`` for several angle counts K at once, up to ``top_n`` grasps each, from one teacher
    pass at the largest K: a scene's K angles are the first K of one draw, so each K's labels are the
    ones its own ``pseudo_label`` trial would give. ``select_pseudo_labels`` takes one K and n <= top_n
    out of it; the angles and top-n studies label once instead of once per value."""
    scale = _begin(ctx)
    if max(angle_counts) > scale.n_angles:  # the scale's grid: the signature cannot know it
        raise ValueError(
            f"label_sets angle_counts={angle_counts!r}: at most the {scale.n_angles} angles of scale {scale.name!r}"
        )
    cols, scenes, used = _label_pass(ctx, scale, angle_counts=angle_counts, top_n=top_n, engine=engine)
    np.savez_compressed(
        ctx.workdir / LABEL_SETS, **{k: (v.astype(str) if k == "scene_id" else v) for k, v in cols.items()}
    )
    ctx.log_artifact(ctx.workdir / LABEL_SETS)
    return {"role": LABEL_SETS_ROLE, "n_scenes": len(scenes), "n_labels": len(cols["rank"]), "engine": used}


@inputs("data", "label_sets")
@reads("sim", "grasp_train", "n_angles")
def select_pseudo_labels(ctx: StepContext, *, angles_sampled: Count = 16, top_n: Count = 1) -> dict[str, Any]:
    """The pseudo-labels of one angle count and top-n, taken from the upstream ``label_sets`` stage:
    the same labels, artifacts and result as a ``pseudo_label`` trial with these parameters."""
    scale = _begin(ctx)
    upstream = ctx.upstream("label_sets")
    counts, most = list(upstream.params.get("angle_counts", [])), int(upstream.params.get("top_n", 1))
    if angles_sampled not in counts or not 1 <= top_n <= most:
        raise ValueError(
            f"select_pseudo_labels angles_sampled={angles_sampled}, top_n={top_n}: stage "
            f"{upstream.stage!r} labelled angle counts {counts} with top_n up to {most}"
        )
    with np.load(upstream.artifact(LABEL_SETS), allow_pickle=False) as stored:
        cols = {name: stored[name] for name in stored.files}
    table, splits = dataset_and_splits(ctx)
    chosen = select_labels(cols, angles_sampled=angles_sampled, top_n=top_n)
    return {
        **write_pseudo_labels(ctx, scale, split_part(table, splits, "train"), chosen),
        "engine": upstream.result.get("engine", ""),
    }


def _label_pass(
    ctx: StepContext, scale: Scale, *, angle_counts: list[int], top_n: int, engine: str
) -> tuple[dict[str, np.ndarray], GraspTable, str]:
    """One teacher pass over every training scene: the label columns of every K, the scenes, the engine."""
    table, splits = dataset_and_splits(ctx)
    scenes = split_part(table, splits, "train")
    use_ray = engine == "ray_data" or (engine == "auto" and len(scenes) >= RAY_DATA_MIN_SCENES)
    labeller = {
        "model_path": str(ctx.upstream("teacher").artifact(MODEL_FILE)),
        "height": scenes.height,
        "width": scenes.width,
        "angle_counts": [int(k) for k in angle_counts],
        "top_n": top_n,
        "n_angles": scale.n_angles,
        "ban_radius_px": scale.grasp_train.ban_radius_px(scenes.width),
        "seed": _seed(ctx, 30),
        "batch_size": scale.grasp_train.eval_batch_size,
        "chunk_size": LABEL_CHUNK_IMAGES,
        "scene_ids": sorted(splits["train"]),
        "allowed_mask": scale.sim.workspace.graspable_mask().tolist(),
        # A pool's workers share the trial's CPUs one each; inline, the trial's process takes them all.
        "threads": 1 if use_ray else max(1, int(ctx.cpus)),
    }
    dataset_dir = ctx.upstream("data").artifact("dataset")
    if use_ray:
        parts = ctx.map_batches(
            TeacherBatchLabeller,
            dataset=dataset_dir,
            fn_kwargs=labeller,
            columns=list(INPUT_COLUMNS),
            rows_per_batch=64,
        )
    else:
        parts = label_dataset_inline(dataset_dir, **labeller)
    return concat_columns(parts), scenes, "ray_data" if use_ray else "inline"


def write_pseudo_labels(
    ctx: StepContext, scale: Scale, scenes: GraspTable, cols: dict[str, np.ndarray]
) -> dict[str, Any]:
    """One label set on ``scenes`` as the ``labels`` dataset artifact and its teacher scores; the result."""
    row_of = {str(scene): i for i, scene in enumerate(scenes.scene_id)}
    index = np.array([row_of[str(scene)] for scene in cols["scene_id"]], dtype=np.int64)
    labelled = scenes.subset(index).with_labels(
        rows=cols["row"].astype(np.int64),
        cols=cols["col"].astype(np.int64),
        angles=cols["angle_index"].astype(np.int64),
        success=True,
        source="teacher",
    )
    out = ctx.workdir / "labels"
    write_dataset(out, labelled, workspace=scenes.workspace, n_angles=scale.n_angles)
    ctx.log_artifact(out, "labels")
    scores = cols["score"].astype(np.float64)
    # The teacher's confidence per label, in the labels' row order: a student may weight by it.
    np.save(ctx.workdir / LABEL_SCORES, scores)
    ctx.log_artifact(ctx.workdir / LABEL_SCORES)
    return {
        "role": PSEUDO_LABELS_ROLE,
        "n_scenes": len(scenes),
        "n_labels": len(index),
        "mean_teacher_score": float(scores.mean()) if len(scores) else float("nan"),
    }
