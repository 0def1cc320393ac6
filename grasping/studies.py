"""Step functions: the only seam between the science and the platform.

Each step is a plain function ``step(ctx, **params) -> dict`` (see ``grasping.context``). The platform
runs it as a Ray task inside an MLflow child run; tests run it in-process with a tiny ctx. Results are
returned as JSON-able values; files (datasets, models, episodes) travel as artifacts.

Data flow of the paper: ``collect_sim_dataset`` -> ``train_affordance`` (all robot experience) ->
``train_teacher`` (a fraction of the human-labelled picks) -> ``pseudo_label`` (every training scene,
labels from the teacher) -> ``train_student`` -> ``evaluate_in_sim`` (picks in the pybullet cell).
Studies that compare label sets of one teacher label once with ``label_sets`` and take each set out
of it with ``select_pseudo_labels``. ``affordance_maps`` (after a student) logs what a teacher and its
student see on the same scenes, as arrays the report draws.

Each step says in its definition what the platform checks and hashes (``grasping.step_base``): its
parameters' ranges in their type hints (a study file out of range is refused when it loads), the
upstream inputs it reads (``@inputs``; a study maps its stages to them) and the parts of the scale it
reads (``@reads``): those parts, and its version, are its ``scale_fingerprint``, so re-sizing a part
keeps the finished runs of every step that does not read it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from annotated_types import MinLen

from grasping.affordance_maps import affordance_maps
from grasping.context import StepContext
from grasping.data import GraspTable, label_subset, read_dataset, split_by_scene, write_dataset
from grasping.data.torch_dataset import GraspDataset
from grasping.episode import collect_attempts, episode_id
from grasping.evaluation_steps import bank_states, check_stage, evaluate_in_sim
from grasping.learning.batch_labeller import (
    INPUT_COLUMNS,
    TeacherBatchLabeller,
    concat_columns,
    label_dataset_inline,
    select_labels,
)
from grasping.learning.config import TrainConfig
from grasping.learning.persist import load_model, save_model
from grasping.learning.training import (
    train_proxy,
    train_student as fit_student,
    train_student_online as fit_student_online,
    train_teacher as fit_teacher,
)
from grasping.live_training import LiveTraining
from grasping.model_card import log_network
from grasping.presets import SCALES, Scale, scale as scale_named
from grasping.step_base import (
    MODEL_FILE,
    Count,
    Fraction,
    Replicate,
    begin as _begin,
    derived_seed as _seed,
    inputs,
    reads,
)

SPLITS = {"train": 0.8, "val": 0.1, "test": 0.1}
LABEL_SCORES = "label_scores.npy"
LABEL_SETS = "label_sets.npz"
"""``label_sets``' artifact: the label columns of every angle count (``batch_labeller.LABEL_COLUMNS``)."""
LABEL_CHUNK_IMAGES = 64
"""Images per backbone call when labelling: measured fastest on CPU (benchmarks/labelling.py)."""
Weighting = Literal["uniform", "teacher_score"]
LabelDraw = Literal["all", "one_per_scene"]
Engine = Literal["auto", "inline", "ray_data"]
STUDENT_REPLICATE_TAG = 1000
"""Offset of a student's own replicate in its seed salt (a teacher replicate r salts with r itself)."""
RAY_DATA_MIN_SCENES = 2000
"""``pseudo_label(engine="auto")`` streams sets at least this large through Ray Data (the paper's 5 000)."""


_STEP_VERSIONS = {"evaluate_in_sim": 2, "train_affordance": 3, "train_teacher": 3, "train_student": 3}
"""Steps whose results changed meaning: the version joins their fingerprint, so older runs are not reused.
Training 2: every epoch augments anew (``fit`` calls ``set_epoch``; before, one augmented copy for all).
Student 3: also judged at its teacher's angles (the paper's protocol). Proxy 3: the epoch of the best
validation balanced accuracy is kept, not the last. Teacher 3: a teacher whose floor of steps stretches
its epochs is validated ``epochs`` times, not every short epoch (its EMA has as many points as any)."""


def _read_settings(scale: str, step: str) -> dict[str, Any]:
    """What of the named scale ``step`` reads (the parts its ``@reads`` declares, and the name; every part
    for a step that declares none) and its version: the one source of both the fingerprint and the
    description, so the two never disagree."""
    parts = dataclasses.asdict(scale_named(scale))
    read = getattr(globals().get(step), "scale_parts", None)
    content = parts if read is None else {k: v for k, v in parts.items() if k == "name" or k in read}
    if step in _STEP_VERSIONS:
        content["step_version"] = _STEP_VERSIONS[step]
    return content


@functools.cache
def scale_fingerprint(scale: str, step: str) -> str:
    """Hash of what the named scale sets for ``step`` (sim, networks, training, augmentation): the
    platform puts it in the step's trial keys, so re-sizing a preset never reuses runs of the old one."""
    blob = json.dumps(_read_settings(scale, step), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def describe_scale(scale: str, step: str) -> dict[str, str | int | float | bool | None]:
    """The settings of the named scale that ``step`` reads, flat (``student_train.lr``; lists as JSON):
    exactly what ``scale_fingerprint`` hashes, which the platform logs as the run's ``scale.*`` params."""
    flat: dict[str, str | int | float | bool | None] = {}

    def walk(value: Any, name: str) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{name}.{k}" if name else str(k))
        elif isinstance(value, (list, tuple)):
            flat[name] = json.dumps(value)
        else:
            flat[name] = value

    walk(_read_settings(scale, step), "")
    return flat


def _replicate_salt(replicate: int) -> tuple[int, ...]:
    """Seed salt of a training replicate (an integer >= 0, as the steps' signatures hold it). Replicate 0
    adds nothing, so its trials keep the seeds (and the results) they had before replicates existed."""
    return (replicate,) if replicate else ()


def _train_config(base: TrainConfig, epochs: int | None) -> TrainConfig:
    if epochs is None:
        return base
    from dataclasses import replace

    return replace(base, epochs=epochs)


def _dataset(ctx: StepContext) -> tuple[GraspTable, dict[str, list[str]]]:
    data = ctx.upstream("data")
    table = read_dataset(data.artifact("dataset"), load_rgb=False)
    splits = json.loads(data.artifact("splits.json").read_text())
    return table, splits


def _part(table: GraspTable, splits: dict[str, list[str]], name: str, *, source: str | None = None) -> GraspTable:
    part = table.select(scene_ids=splits[name])
    return part.select(source=source) if source is not None else part


def _save(ctx: StepContext, model: torch.nn.Module, *, role: str, meta: dict[str, Any]) -> None:
    """The project's model file (what every loader reads) and the same network as an MLflow model."""
    meta = {"role": role, **meta}
    path = save_model(model, ctx.workdir / MODEL_FILE, meta=meta)
    ctx.log_artifact(path, "model")
    log_network(ctx, model, role=role, meta=meta)


@inputs()
@reads("sim", "n_angles")
def collect_sim_dataset(ctx: StepContext, *, n_human: int = 2000, n_robot: int = 3000) -> dict[str, Any]:
    """Picks in the pybullet cell by the human-like oracle (labelled set) and the exploring policy
    (robot experience), written as one dataset with episode-level train/val/test splits."""
    scale = _begin(ctx)
    jobs = [("human", n_human, _seed(ctx, 1)), ("robot", n_robot, _seed(ctx, 2))]
    parts = ctx.map(_collect, [(scale.sim, labeller, n, seed) for labeller, n, seed in jobs])
    attempts = [a for part in parts for a in part]
    out = ctx.workdir / "dataset"
    write_dataset(out, attempts, workspace=scale.sim.workspace, n_angles=scale.n_angles)
    table = read_dataset(out, load_rgb=False)
    # Split each source on its own, by whole epochs: every split gets human-labelled scenes to judge on,
    # and near-identical picks of one bin-clearing epoch never straddle train and validation.
    splits: dict[str, list[str]] = {name: [] for name in SPLITS}
    for source in ("human", "robot"):
        parts = split_by_scene(table.select(source=source), fractions=SPLITS, seed=_seed(ctx, 3), group_of=episode_id)
        for name, part in parts.items():
            splits[name].extend(sorted(set(part.scene_id.astype(str))))
    (ctx.workdir / "splits.json").write_text(json.dumps(splits))
    ctx.log_artifact(out, "dataset")
    ctx.log_artifact(ctx.workdir / "splits.json")
    result: dict[str, Any] = {"n_attempts": len(table)}
    for source in ("human", "robot"):
        part = table.select(source=source)
        result[f"n_{source}"] = len(part)
        result[f"{source}_success_rate"] = float(part.success.mean()) if len(part) else float("nan")
    result.update({f"n_{name}_scenes": len(ids) for name, ids in splits.items()})
    ctx.log_metrics({k: v for k, v in result.items() if isinstance(v, float)})
    return result


def _collect(job: tuple[Any, str, int, int]) -> list:
    config, labeller, n, seed = job
    return collect_attempts(config=config, seed=seed, n_attempts=n, labeller=labeller, scene_prefix=labeller[0])


@inputs("data")
@reads("sim", "proxy_net", "proxy_train", "augment", "n_angles")
def train_affordance(ctx: StepContext, *, epochs: Count | None = None) -> dict[str, Any]:
    """Algorithm 3: the affordance proxy on all robot experience (human-chosen and exploring picks)."""
    scale = _begin(ctx)
    table, splits = _dataset(ctx)
    train = GraspDataset(
        _part(table, splits, "train"), n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 10)
    )
    val = GraspDataset(_part(table, splits, "val"), n_angles=scale.n_angles, augment=None, seed=0)
    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = train_proxy(
        train,
        val_ds=val,
        net_config=scale.proxy_net,
        train_config=_train_config(scale.proxy_train, epochs),
        seed=_seed(ctx, 11),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        hooks=live.hooks,
    )
    live.finish(history)
    _save(ctx, model, role="proxy", meta={"scale": scale.name})
    kept = history[int(history[-1].get("best_epoch", len(history) - 1))]  # the epoch whose weights it keeps
    return {
        "balanced_accuracy": float(kept.get("val_balanced_accuracy", float("nan"))),
        "accuracy": float(kept.get("val_accuracy", float("nan"))),
        "kept_epoch": int(kept.get("epoch", len(history) - 1)),
        "last_balanced_accuracy": float(history[-1].get("val_balanced_accuracy", float("nan"))),
        "n_train": len(train),
        "n_val": len(val),
    }


def _grasp_result(history: list[dict[str, float]], n_train: int, *, role: str) -> dict[str, Any]:
    """The last epoch's judged metrics, and the role the model plays (what the report groups by)."""
    last = history[-1]
    keys = (
        "proxy_success_rate_ema",
        "proxy_success_rate",
        "entropy",
        "top5_rate",
        "val_loss",
        "teacher_angle_proxy_success_rate_ema",
        "teacher_angle_proxy_success_rate",
    )
    out = {k: float(last[k]) for k in keys if k in last}
    out["n_train"] = n_train
    out["role"] = role
    return out


@inputs("data", "proxy")
@reads("sim", "grasp_net", "grasp_train", "augment", "n_angles")
def train_teacher(
    ctx: StepContext, *, label_fraction: Fraction, epochs: Count | None = None, replicate: Replicate = 0
) -> dict[str, Any]:
    """Algorithm 1: imitation on ``label_fraction`` of the human-labelled training picks; judged every
    epoch by the proxy on the human-labelled validation scenes.

    ``replicate`` > 0 draws another labelled subset and another initialisation on the same dataset (and
    its student inherits the replicate): cheaper than a new ``seed``, which recollects the data."""
    scale = _begin(ctx)
    salt = _replicate_salt(replicate)
    table, splits = _dataset(ctx)
    labelled = label_subset(_part(table, splits, "train", source="human"), label_fraction, _seed(ctx, 20, *salt))
    train = GraspDataset(labelled, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 21, *salt))
    val = GraspDataset(_part(table, splits, "val", source="human"), n_angles=scale.n_angles, augment=None, seed=0)
    proxy = load_model(ctx.upstream("proxy").artifact(MODEL_FILE))
    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = fit_teacher(
        train,
        val_ds=val,
        proxy=proxy,
        net_config=scale.grasp_net,
        train_config=_train_config(scale.grasp_train, epochs),
        seed=_seed(ctx, 22, *salt),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        allowed_mask=scale.sim.workspace.graspable_mask(),
        hooks=live.hooks,
    )
    live.finish(history)
    _save(ctx, model, role="teacher", meta={"label_fraction": label_fraction, "scale": scale.name})
    return {**_grasp_result(history, len(train), role="teacher"), "n_labels": len(labelled)}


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
    return {**_write_pseudo_labels(ctx, scale, scenes, cols), "engine": used}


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
    return {"n_scenes": len(scenes), "n_labels": len(cols["rank"]), "engine": used}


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
    table, splits = _dataset(ctx)
    chosen = select_labels(cols, angles_sampled=angles_sampled, top_n=top_n)
    return {
        **_write_pseudo_labels(ctx, scale, _part(table, splits, "train"), chosen),
        "engine": upstream.result.get("engine", ""),
    }


def _label_pass(
    ctx: StepContext, scale: Scale, *, angle_counts: list[int], top_n: int, engine: str
) -> tuple[dict[str, np.ndarray], GraspTable, str]:
    """One teacher pass over every training scene: the label columns of every K, the scenes, the engine."""
    table, splits = _dataset(ctx)
    scenes = _part(table, splits, "train")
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


def _write_pseudo_labels(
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
        "n_scenes": len(scenes),
        "n_labels": len(index),
        "mean_teacher_score": float(scores.mean()) if len(scores) else float("nan"),
    }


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
        salt = _replicate_salt(ctx.upstream("teacher").params.get("replicate", 0))
    except KeyError:  # a study whose student does not need the teacher stage
        salt = ()
    if _replicate_salt(replicate):  # tagged, so that it never coincides with a teacher replicate's salt
        salt = (*salt, STUDENT_REPLICATE_TAG + replicate)
    table, splits = _dataset(ctx)
    upstream = ctx.upstream("pseudo_labels")
    labels = read_dataset(upstream.artifact("labels"), load_rgb=False)
    weights = None
    if weighting == "teacher_score":
        weights = np.load(upstream.artifact(LABEL_SCORES))
        if len(weights) != len(labels):
            raise ValueError(f"train_student: {len(weights)} label scores for {len(labels)} labels in {upstream.stage}")
    train = GraspDataset(labels, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 40, *salt))
    val_table = _part(table, splits, "val", source="human")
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
        train_config=_train_config(scale.student_train, epochs),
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
    _save(ctx, model, role="student", meta={"scale": scale.name, "weighting": weighting, "label_draw": label_draw})
    return _grasp_result(history, len(train), role="student")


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
    salt = _replicate_salt(teacher.params.get("replicate", 0))
    if _replicate_salt(replicate):
        salt = (*salt, STUDENT_REPLICATE_TAG + replicate)
    table, splits = _dataset(ctx)
    train_rows = _part(table, splits, "train")
    _, first = np.unique(train_rows.scene_id.astype(str), return_index=True)  # one item per scene
    scenes = train_rows.subset(np.sort(first))
    train = GraspDataset(scenes, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 40, *salt))
    val_table = _part(table, splits, "val", source="human")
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
        train_config=_train_config(scale.student_train, epochs),
        seed=_seed(ctx, 41, *salt),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        allowed_mask=scale.sim.workspace.graspable_mask(),
        hooks=live.hooks,
        teacher_angle_ds=at_teacher,
    )
    live.finish(history)
    _save(
        ctx,
        model,
        role="student",
        meta={"scale": scale.name, "labels": "online", "angles_sampled": angles_sampled, "top_n": top_n},
    )
    return _grasp_result(history, len(train), role="student")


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


# Steps of other modules, named here in study files, and the scales the steps run at (the platform reads SCALES).
__all__ = ["SCALES", "affordance_maps", "bank_states", "check_stage", "evaluate_in_sim"]
