"""The student steps: a student trained on its teacher's offline pseudo-labels (``train_student``: every
label, or one per scene per step, uniform or weighted by teacher score), or on labels the teacher makes
on every augmented batch as in the released code (``train_student_online``); each judged by the proxy
at the human angle and at its teacher's angles (the paper's protocol). Study files name them as
``grasping.studies:...`` (re-exported there).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grasping.context import StepContext
from grasping.data import GraspTable, read_dataset
from grasping.data.torch_dataset import GraspDataset
from grasping.learning.batch_labeller import concat_columns, label_dataset_inline
from grasping.learning.persist import load_model
from grasping.learning.training import train_student as fit_student, train_student_online as fit_student_online
from grasping.live_training import LiveTraining
from grasping.presets import Scale
from grasping.step_base import MODEL_FILE, Count, Replicate, begin as _begin, derived_seed as _seed, inputs, reads
from grasping.step_data import (
    LABEL_CHUNK_IMAGES,
    LABEL_SCORES,
    STUDENT_REPLICATE_TAG,
    LabelDraw,
    Weighting,
    dataset_and_splits,
    grasp_result,
    replicate_salt,
    save_network,
    split_part,
    train_config,
)


@inputs("data", "pseudo_labels", "proxy", optional=("teacher",))
@reads("sim", "grasp_net", "student_train", "augment", "n_angles", via_inputs=("grasp_train",))
def train_student(
    ctx: StepContext,
    *,
    epochs: Count | None = None,
    weighting: Weighting = "uniform",
    label_draw: LabelDraw = "all",
    replicate: Replicate = 0,
) -> dict[str, Any]:
    """Algorithm 2, second half: a fresh network trained exactly as the teacher on the pseudo-labels,
    judged by the proxy on the same validation scenes as the teacher.

    ``weighting="teacher_score"`` resamples the labels in proportion to the teacher's confidence in each
    (the paper's open question for top-n labels); the paper's own recipe is ``uniform``.
    ``label_draw="all"`` makes an epoch one pass over every label (with top-n, n times the steps of
    top-1); ``"one_per_scene"`` one label per scene (drawn by ``weighting``), the same steps for every n,
    as the authors' released code trains top-n. The student of a
    teacher ``replicate`` (when the study's student needs the teacher stage) seeds itself as that replicate.
    Its own ``replicate`` > 0 retrains it from the same pseudo-labels with another initialisation and
    draw of batches and augmentations: how much of a difference between students is training noise."""
    scale = _begin(ctx)
    try:  # a replicate is one whole teacher -> student chain: the student takes its teacher's
        salt = replicate_salt(ctx.upstream("teacher").params.get("replicate", 0))
    except KeyError:  # a study whose student does not need the teacher stage
        salt = ()
    if replicate_salt(replicate):  # tagged, so that it never coincides with a teacher replicate's salt
        salt = (*salt, STUDENT_REPLICATE_TAG + replicate)
    table, splits = dataset_and_splits(ctx)
    upstream = ctx.upstream("pseudo_labels")
    labels = read_dataset(upstream.artifact("labels"), load_rgb=False)
    weights = None
    if weighting == "teacher_score":
        weights = np.load(upstream.artifact(LABEL_SCORES))
        if len(weights) != len(labels):
            raise ValueError(f"train_student: {len(weights)} label scores for {len(labels)} labels in {upstream.stage}")
    train = GraspDataset(labels, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 40, *salt))
    val_table = split_part(table, splits, "val", source="human")
    val = GraspDataset(val_table, n_angles=scale.n_angles, augment=None, seed=0)
    at_teacher = None
    try:
        teacher = ctx.upstream("teacher")
    except KeyError:  # no teacher stage: only the human-angle judging
        teacher = None
    if teacher is not None:
        at_teacher = GraspDataset(
            _at_teacher_angles(
                ctx,
                scale,
                val_table,
                teacher_path=teacher.artifact(MODEL_FILE),
                angles_sampled=int(upstream.params.get("angles_sampled", 16)),
                top_n=int(upstream.params.get("top_n", 1)),
            ),
            n_angles=scale.n_angles,
            augment=None,
            seed=0,
        )
    proxy = load_model(ctx.upstream("proxy").artifact(MODEL_FILE))
    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = fit_student(
        train,
        val_ds=val,
        proxy=proxy,
        net_config=scale.grasp_net,
        train_config=train_config(scale.student_train, epochs),
        seed=_seed(ctx, 41, *salt),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        allowed_mask=scale.sim.workspace.graspable_mask(),
        hooks=live.hooks,
        sample_weights=weights,
        groups=list(labels.scene_id) if label_draw == "one_per_scene" else None,
        teacher_angle_ds=at_teacher,
    )
    live.finish(history)
    meta = {"scale": scale.name, "weighting": weighting, "label_draw": label_draw}
    save_network(ctx, model, role="student", meta=meta)
    return grasp_result(history, len(train), role="student")


@inputs("data", "teacher", "proxy")
@reads("sim", "grasp_net", "student_train", "augment", "n_angles", via_inputs=("grasp_train",))
def train_student_online(
    ctx: StepContext,
    *,
    angles_sampled: Count = 16,
    top_n: Count = 1,
    epochs: Count | None = None,
    replicate: Replicate = 0,
) -> dict[str, Any]:
    """The released code's student: every training scene (labelled and unlabelled, its own label unused)
    labelled by the teacher on each augmented batch as it trains, ``angles_sampled`` of the 64 angles and
    the n-th of ``top_n`` grasps drawn per batch (``grasping.learning.online_labels``); no pseudo-label
    stage. Trained and judged as ``train_student`` (both judging protocols); ``replicate`` as there."""
    scale = _begin(ctx)
    if angles_sampled > scale.n_angles:  # the scale's grid: the signature cannot know it
        raise ValueError(
            f"train_student_online angles_sampled={angles_sampled}: at most the {scale.n_angles} "
            f"angles of scale {scale.name!r}"
        )
    teacher = ctx.upstream("teacher")
    salt = replicate_salt(teacher.params.get("replicate", 0))
    if replicate_salt(replicate):
        salt = (*salt, STUDENT_REPLICATE_TAG + replicate)
    table, splits = dataset_and_splits(ctx)
    train_rows = split_part(table, splits, "train")
    _, first = np.unique(train_rows.scene_id.astype(str), return_index=True)  # one item per scene
    scenes = train_rows.subset(np.sort(first))
    train = GraspDataset(scenes, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 40, *salt))
    val_table = split_part(table, splits, "val", source="human")
    val = GraspDataset(val_table, n_angles=scale.n_angles, augment=None, seed=0)
    at_teacher = GraspDataset(
        _at_teacher_angles(
            ctx, scale, val_table, teacher_path=teacher.artifact(MODEL_FILE), angles_sampled=angles_sampled, top_n=top_n
        ),
        n_angles=scale.n_angles,
        augment=None,
        seed=0,
    )
    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = fit_student_online(
        train,
        teacher=load_model(teacher.artifact(MODEL_FILE)),
        angles_sampled=angles_sampled,
        top_n=top_n,
        val_ds=val,
        proxy=load_model(ctx.upstream("proxy").artifact(MODEL_FILE)),
        net_config=scale.grasp_net,
        train_config=train_config(scale.student_train, epochs),
        seed=_seed(ctx, 41, *salt),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        allowed_mask=scale.sim.workspace.graspable_mask(),
        hooks=live.hooks,
        teacher_angle_ds=at_teacher,
    )
    live.finish(history)
    save_network(
        ctx,
        model,
        role="student",
        meta={"scale": scale.name, "labels": "online", "angles_sampled": angles_sampled, "top_n": top_n},
    )
    return grasp_result(history, len(train), role="student")


def _at_teacher_angles(
    ctx: StepContext, scale: Scale, val: GraspTable, *, teacher_path: Path, angles_sampled: int, top_n: int
) -> GraspTable:
    """The validation scenes at the angle the teacher chooses among ``angles_sampled`` of the 64 (drawn as
    when labelling), its ``top_n``-th label where it has that many: where the paper judges a student."""
    scene_ids = sorted(set(val.scene_id.astype(str)))
    cols = concat_columns(
        label_dataset_inline(
            ctx.upstream("data").artifact("dataset"),
            model_path=str(teacher_path),
            height=val.height,
            width=val.width,
            angle_counts=[angles_sampled],
            top_n=top_n,
            n_angles=scale.n_angles,
            ban_radius_px=scale.grasp_train.ban_radius_px(val.width),
            seed=_seed(ctx, 30),
            batch_size=scale.grasp_train.eval_batch_size,
            chunk_size=LABEL_CHUNK_IMAGES,
            scene_ids=scene_ids,
            allowed_mask=scale.sim.workspace.graspable_mask().tolist(),
            threads=max(1, int(ctx.cpus)),
        )
    )
    chosen: dict[str, int] = {}  # scene -> the row of its top_n-th label (or its last, if fewer)
    for i, (scene, rank) in enumerate(zip(cols["scene_id"].astype(str), cols["rank"].astype(np.int64))):
        if rank < top_n and (scene not in chosen or rank > cols["rank"][chosen[scene]]):
            chosen[scene] = i
    missing = [sc for sc in scene_ids if sc not in chosen]
    if missing:
        raise ValueError(f"train_student: the teacher labelled no grasp in validation scene {missing[0]!r}")
    rows = [chosen[str(sc)] for sc in val.scene_id]
    return val.with_labels(
        rows=cols["row"][rows].astype(np.int64),
        cols=cols["col"][rows].astype(np.int64),
        angles=cols["angle_index"][rows].astype(np.int64),
        success=True,
        source="teacher",
    )
