"""The recipes of the paper's three networks, each a call of the shared loop (``grasping.learning.loop.fit``):
``train_teacher`` (imitation of the human labels, Algorithm 1), ``train_student`` and
``train_student_online`` (the teacher's pseudo-labels, offline or made on every batch as in the released
code), and ``train_proxy`` (the affordance proxy on all robot experience, Algorithm 3, kept at its best
validation balanced accuracy). Teacher and students are validated on the human-labelled validation scenes
by the proxy, students at the human angle and at their teacher's angles (metrics prefixed
``teacher_angle_``); the proxy by its own balanced accuracy on the validation picks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from torch import nn
from torch.utils.data import Dataset

from grasping.learning.config import NetConfig, TrainConfig
from grasping.learning.hooks import TrainHooks
from grasping.learning.loop import fit, mean_loss, seed_all
from grasping.learning.metrics import evaluate_with_proxy
from grasping.learning.online_labels import LossFn, OnlineLabelLoss
from grasping.learning.proxy import (
    ProxyLoss,
    balanced_accuracy_from,
    balanced_weights,
    predict_at_labels,
    success_labels,
)
from grasping.learning.teacher import ImitationLoss
from grasping.nets.rotation import RotationNet

TEACHER_ANGLE = "teacher_angle_"
"""Prefix of the proxy metrics of a student judged at its teacher's angles (the paper's protocol)."""


def _grasp_val_fn(
    val_ds: Dataset | None,
    proxy: nn.Module | None,
    loss_fn: LossFn,
    config: TrainConfig,
    seed: int,
    allowed_mask: np.ndarray | None,
    teacher_angle_ds: Dataset | None = None,
) -> Callable[[nn.Module], dict[str, float]] | None:
    if val_ds is None or len(val_ds) == 0:
        return None
    side = int(val_ds[0]["depth"].shape[-1])

    def judged(model: nn.Module, ds: Dataset) -> dict[str, float]:
        return evaluate_with_proxy(
            model,
            proxy,
            ds,
            batch_size=config.eval_batch_size,
            n_angles=config.n_angles,
            ban_radius_px=config.ban_radius_px(side),
            allowed_mask=allowed_mask,
        )

    def val_fn(model: nn.Module) -> dict[str, float]:
        out = {"val_loss": mean_loss(model, val_ds, loss_fn, batch_size=config.eval_batch_size, seed=seed)}
        if proxy is not None:
            proxy.to(next(model.parameters()).device)
            out.update(judged(model, val_ds))
            if teacher_angle_ds is not None:
                out.update({f"{TEACHER_ANGLE}{k}": v for k, v in judged(model, teacher_angle_ds).items()})
        return out

    return val_fn


def _train_grasp_net(
    train_ds: Dataset,
    *,
    val_ds: Dataset | None,
    proxy: nn.Module | None,
    net_config: NetConfig,
    train_config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None,
    progress: bool,
    on_epoch: Callable[[dict[str, float]], None] | None,
    allowed_mask: np.ndarray | None,
    sample_weights: Sequence[float] | np.ndarray | None = None,
    groups: Sequence[object] | np.ndarray | None = None,
    teacher_angle_ds: Dataset | None = None,
    wrap_loss: Callable[[LossFn], LossFn] | None = None,
    hooks: TrainHooks | None = None,
) -> tuple[RotationNet, list[dict[str, float]]]:
    seed_all(seed)
    model = RotationNet.from_config(net_config)
    loss_fn = ImitationLoss.from_config(train_config)
    # validation keeps the plain loss on the human labels, whatever labels the training batches get
    history = fit(
        model,
        train_ds,
        loss_fn=loss_fn if wrap_loss is None else wrap_loss(loss_fn),
        config=train_config,
        seed=seed,
        checkpoint_dir=checkpoint_dir,
        val_fn=_grasp_val_fn(val_ds, proxy, loss_fn, train_config, seed, allowed_mask, teacher_angle_ds),
        on_epoch=on_epoch,
        progress=progress,
        ema_keys=("proxy_success_rate", f"{TEACHER_ANGLE}proxy_success_rate"),
        sample_weights=sample_weights,
        groups=groups,
        hooks=hooks,
    )
    return model, history


def train_teacher(
    train_ds: Dataset,
    *,
    val_ds: Dataset | None = None,
    proxy: nn.Module | None = None,
    net_config: NetConfig,
    train_config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None = None,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    allowed_mask: np.ndarray | None = None,
    hooks: TrainHooks | None = None,
) -> tuple[RotationNet, list[dict[str, float]]]:
    """Algorithm 1 on labelled attempts. With ``val_ds`` each epoch logs ``val_loss``; with a ``proxy``
    too, the proxy metrics at the dataset's angles and ``proxy_success_rate_ema`` (alpha 0.8)."""
    return _train_grasp_net(
        train_ds,
        val_ds=val_ds,
        proxy=proxy,
        net_config=net_config,
        train_config=train_config,
        seed=seed,
        checkpoint_dir=checkpoint_dir,
        progress=progress,
        on_epoch=on_epoch,
        allowed_mask=allowed_mask,
        hooks=hooks,
    )


def train_student(
    train_ds: Dataset,
    *,
    val_ds: Dataset | None = None,
    proxy: nn.Module | None = None,
    net_config: NetConfig,
    train_config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None = None,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    allowed_mask: np.ndarray | None = None,
    sample_weights: Sequence[float] | np.ndarray | None = None,
    groups: Sequence[object] | np.ndarray | None = None,
    teacher_angle_ds: Dataset | None = None,
    hooks: TrainHooks | None = None,
) -> tuple[RotationNet, list[dict[str, float]]]:
    """Algorithm 2's second half: a fresh net trained exactly as the teacher on pseudo-labelled scenes
    (a ``PseudoLabelDataset`` of labelled and unlabelled scenes). ``val_ds`` holds the validation scenes
    at their human-labelled angles (the teacher is judged there); ``teacher_angle_ds`` the same scenes at
    the angles the teacher chose among the K it sampled (the n-th label for top-n), which is where the
    paper judges the student: its metrics carry the prefix ``teacher_angle_``.
    ``sample_weights`` (e.g. the teacher's score of each label, the paper's open question for top-n)
    turn uniform shuffling into weighted resampling; the paper trains with uniform weights. ``groups``
    (each label's scene) makes an epoch one label per scene, as the released code trains top-n."""
    labels = success_labels(train_ds)
    if not np.all(labels == 1):
        raise ValueError(f"train_student: pseudo-labels are successes; train_ds has {int((labels != 1).sum())} others")
    return _train_grasp_net(
        train_ds,
        val_ds=val_ds,
        proxy=proxy,
        net_config=net_config,
        train_config=train_config,
        seed=seed,
        checkpoint_dir=checkpoint_dir,
        progress=progress,
        on_epoch=on_epoch,
        allowed_mask=allowed_mask,
        sample_weights=sample_weights,
        groups=groups,
        teacher_angle_ds=teacher_angle_ds,
        hooks=hooks,
    )


def train_student_online(
    train_ds: Dataset,
    *,
    teacher: nn.Module,
    angles_sampled: int,
    top_n: int,
    val_ds: Dataset | None = None,
    proxy: nn.Module | None = None,
    net_config: NetConfig,
    train_config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None = None,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    allowed_mask: np.ndarray | None = None,
    teacher_angle_ds: Dataset | None = None,
    hooks: TrainHooks | None = None,
) -> tuple[RotationNet, list[dict[str, float]]]:
    """The released code's student: ``train_ds``'s scenes (their own labels unused) labelled by ``teacher``
    on every augmented batch, ``angles_sampled`` angles and the n-th of ``top_n`` drawn per batch
    (``OnlineLabelLoss``); validation as ``train_student``."""
    side = int(train_ds[0]["depth"].shape[-1])

    def online(base: LossFn) -> LossFn:
        return OnlineLabelLoss(
            base=base,
            teacher=teacher,
            angles_sampled=angles_sampled,
            top_n=top_n,
            n_angles=train_config.n_angles,
            ban_radius_px=train_config.ban_radius_px(side),
            allowed_mask=allowed_mask,
        )

    return _train_grasp_net(
        train_ds,
        val_ds=val_ds,
        proxy=proxy,
        net_config=net_config,
        train_config=train_config,
        seed=seed,
        checkpoint_dir=checkpoint_dir,
        progress=progress,
        on_epoch=on_epoch,
        allowed_mask=allowed_mask,
        teacher_angle_ds=teacher_angle_ds,
        wrap_loss=online,
        hooks=hooks,
    )


def train_proxy(
    train_ds: Dataset,
    *,
    val_ds: Dataset | None = None,
    net_config: NetConfig,
    train_config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None = None,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    hooks: TrainHooks | None = None,
) -> tuple[RotationNet, list[dict[str, float]]]:
    """Algorithm 3 with balanced resampling; with ``val_ds`` each epoch logs ``val_loss``,
    ``val_accuracy`` and ``val_balanced_accuracy`` (the paper: 80%), and the model returned is the
    epoch's with the best validation balanced accuracy (``best_epoch``): a judge is kept at its best."""
    seed_all(seed)
    model = RotationNet.from_config(net_config)
    loss_fn = ProxyLoss.from_config(train_config)
    val_fn = None
    if val_ds is not None and len(val_ds) > 0:

        def val_fn(net: nn.Module) -> dict[str, float]:
            probs, labels = predict_at_labels(
                net, val_ds, batch_size=train_config.eval_batch_size, n_angles=train_config.n_angles
            )
            return {
                "val_loss": mean_loss(net, val_ds, loss_fn, batch_size=train_config.eval_batch_size, seed=seed),
                "val_accuracy": float(((probs > 0.5) == (labels > 0.5)).mean()),
                "val_balanced_accuracy": balanced_accuracy_from(probs, labels),
            }

    history = fit(
        model,
        train_ds,
        loss_fn=loss_fn,
        config=train_config,
        seed=seed,
        checkpoint_dir=checkpoint_dir,
        val_fn=val_fn,
        on_epoch=on_epoch,
        progress=progress,
        sample_weights=balanced_weights(success_labels(train_ds)),
        keep_best="val_balanced_accuracy" if val_fn is not None else None,
        hooks=hooks,
    )
    return model, history
