"""The step functions of the simulated studies: with ``grasping.context``, the seam between the science
and the platform.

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

The simulated studies name every step as ``grasping.studies:NAME`` (the real cell's evaluation is
``grasping.real_evaluation:evaluate_on_cell``); this module defines the data, proxy and teacher steps and
what the platform reads of a step module (``SCALES``, ``ALIAS_CODES``, ``scale_fingerprint``,
``describe_scale``, ``check_stage``), and re-exports the others from where they live: labelling
(``grasping.labelling_steps``), students (``grasping.student_steps``), evaluation and the bank
(``grasping.evaluation_steps``, and their study-file check ``check_stage``: ``grasping.evaluation_check``),
affordance maps (``grasping.affordance_maps``), the proxy refit with the policies' picks
(``grasping.proxy_refit``); what they share is in ``grasping.step_data`` and
``grasping.step_base``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from typing import Any

from grasping.affordance_maps import affordance_maps
from grasping.context import StepContext
from grasping.data import label_subset, read_dataset, split_by_scene, write_dataset
from grasping.data.torch_dataset import GraspDataset
from grasping.episode import collect_attempts, episode_id
from grasping.evaluation_check import check_stage
from grasping.evaluation_steps import bank_states, evaluate_in_sim
from grasping.labelling_steps import label_sets, pseudo_label, select_pseudo_labels
from grasping.learning.persist import load_model
from grasping.learning.training import train_teacher as fit_teacher
from grasping.live_training import LiveTraining
from grasping.presets import SCALES, scale as scale_named
from grasping.proxy_refit import refit_affordance
from grasping.step_base import (
    ALIAS_CODES,
    MODEL_FILE,
    Count,
    Fraction,
    Replicate,
    begin as _begin,
    derived_seed as _seed,
    inputs,
    reads,
)
from grasping.step_data import (
    SPLITS,
    dataset_and_splits,
    fit_and_save_proxy,
    grasp_result,
    replicate_salt,
    save_network,
    split_part,
    train_config,
)
from grasping.student_steps import train_student, train_student_online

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
    table, splits = dataset_and_splits(ctx)
    train = GraspDataset(
        split_part(table, splits, "train"), n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 10)
    )
    val = GraspDataset(split_part(table, splits, "val"), n_angles=scale.n_angles, augment=None, seed=0)
    _, history, kept = fit_and_save_proxy(
        ctx, scale=scale, train=train, val=val, epochs=epochs, seed=_seed(ctx, 11), meta={}
    )
    return {
        "role": "proxy",
        "balanced_accuracy": float(kept.get("val_balanced_accuracy", float("nan"))),
        "accuracy": float(kept.get("val_accuracy", float("nan"))),
        "kept_epoch": int(kept.get("epoch", len(history) - 1)),
        "last_balanced_accuracy": float(history[-1].get("val_balanced_accuracy", float("nan"))),
        "n_train": len(train),
        "n_val": len(val),
    }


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
    salt = replicate_salt(replicate)
    table, splits = dataset_and_splits(ctx)
    labelled = label_subset(split_part(table, splits, "train", source="human"), label_fraction, _seed(ctx, 20, *salt))
    train = GraspDataset(labelled, n_angles=scale.n_angles, augment=scale.augment, seed=_seed(ctx, 21, *salt))
    val = GraspDataset(split_part(table, splits, "val", source="human"), n_angles=scale.n_angles, augment=None, seed=0)
    proxy = load_model(ctx.upstream("proxy").artifact(MODEL_FILE))
    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = fit_teacher(
        train,
        val_ds=val,
        proxy=proxy,
        net_config=scale.grasp_net,
        train_config=train_config(scale.grasp_train, epochs),
        seed=_seed(ctx, 22, *salt),
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        allowed_mask=scale.sim.workspace.graspable_mask(),
        hooks=live.hooks,
    )
    live.finish(history)
    save_network(ctx, model, role="teacher", meta={"label_fraction": label_fraction, "scale": scale.name})
    return {**grasp_result(history, len(train), role="teacher"), "n_labels": len(labelled)}


# Steps of other modules, named here in study files (``grasping.studies:NAME``), the scales the steps
# run at and how aliases shorten their parameters (the platform reads SCALES and ALIAS_CODES).
__all__ = [
    "ALIAS_CODES",
    "SCALES",
    "affordance_maps",
    "bank_states",
    "check_stage",
    "evaluate_in_sim",
    "label_sets",
    "pseudo_label",
    "refit_affordance",
    "select_pseudo_labels",
    "train_student",
    "train_student_online",
]
