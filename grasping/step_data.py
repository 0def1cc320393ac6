"""What the training steps share (``grasping.studies``, ``grasping.labelling_steps``,
``grasping.student_steps``): the dataset and its episode splits read from the ``data`` input, one split
(optionally one source) of it, a preset's training config with its epochs overridden, a replicate's
seed salt, a trained network saved as the project's model file and as an MLflow model, the proxy trained
and saved (its data and step vary), and the last-epoch result of a grasp network.
"""

from __future__ import annotations

import json
from typing import Any, Literal

import torch

from grasping.context import StepContext
from grasping.data import GraspTable, read_dataset
from grasping.learning.config import TrainConfig
from grasping.learning.persist import save_model
from grasping.model_card import log_network
from grasping.step_base import MODEL_FILE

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


def replicate_salt(replicate: int) -> tuple[int, ...]:
    """Seed salt of a training replicate (an integer >= 0, as the steps' signatures hold it). Replicate 0
    adds nothing, so its trials keep the seeds (and the results) they had before replicates existed."""
    return (replicate,) if replicate else ()


def train_config(base: TrainConfig, epochs: int | None) -> TrainConfig:
    if epochs is None:
        return base
    from dataclasses import replace

    return replace(base, epochs=epochs)


def dataset_and_splits(ctx: StepContext) -> tuple[GraspTable, dict[str, list[str]]]:
    data = ctx.upstream("data")
    table = read_dataset(data.artifact("dataset"), load_rgb=False)
    splits = json.loads(data.artifact("splits.json").read_text())
    return table, splits


def split_part(table: GraspTable, splits: dict[str, list[str]], name: str, *, source: str | None = None) -> GraspTable:
    part = table.select(scene_ids=splits[name])
    return part.select(source=source) if source is not None else part


def save_network(ctx: StepContext, model: torch.nn.Module, *, role: str, meta: dict[str, Any]) -> None:
    """The project's model file (what every loader reads) and the same network as an MLflow model."""
    meta = {"role": role, **meta}
    path = save_model(model, ctx.workdir / MODEL_FILE, meta=meta)
    ctx.log_artifact(path, "model")
    log_network(ctx, model, role=role, meta=meta)


def fit_and_save_proxy(
    ctx: StepContext, *, scale: Any, train: Any, val: Any, epochs: int | None, seed: int, meta: dict[str, Any]
) -> tuple[torch.nn.Module, list[dict[str, float]], dict[str, float]]:
    """Algorithm 3 on the ``train`` dataset, judged by ``val`` every epoch, its epochs and metrics logged
    live; saved as the trial's proxy. Returns the network, the history and the history's entry of the
    epoch whose weights it keeps (the best by validation balanced accuracy)."""
    from grasping.learning.training import train_proxy
    from grasping.live_training import LiveTraining

    live = LiveTraining(ctx)  # epochs, step losses, progress and system metrics as it trains
    model, history = train_proxy(
        train,
        val_ds=val,
        net_config=scale.proxy_net,
        train_config=train_config(scale.proxy_train, epochs),
        seed=seed,
        checkpoint_dir=ctx.checkpoint_dir,
        progress=False,
        hooks=live.hooks,
    )
    live.finish(history)
    save_network(ctx, model, role="proxy", meta={"scale": scale.name, **meta})
    return model, history, history[int(history[-1].get("best_epoch", len(history) - 1))]


def grasp_result(history: list[dict[str, float]], n_train: int, *, role: str) -> dict[str, Any]:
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
