"""The training loop shared by teacher, student and proxy (their recipes are ``grasping.learning.training``).

``fit`` is the paper's recipe: Adam (or AdamW), lr 1e-3, weight decay 1e-5, a cosine schedule (stepped
per batch) down to the minimum lr, a checkpoint after every epoch (and inside a long one, every
``checkpoint_every_s``), and a restarted call that finds a checkpoint continues where it was written.
Every epoch reseeds torch, numpy and the shuffling from (seed, epoch), and a checkpoint inside an epoch
carries the global random states, so a resumed run draws the same batches, distant angles and noise as
an unbroken one.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, Sampler, WeightedRandomSampler
from tqdm.auto import tqdm

from grasping.learning.config import TrainConfig
from grasping.learning.hooks import TrainHooks
from grasping.learning.metrics import ema
from grasping.learning.online_labels import LossFn
from grasping.learning.sampling import OnePerGroup

CHECKPOINT_NAME = "last.pt"
BEST_NAME = "best.pt"
"""Beside the last checkpoint: the weights of the best epoch so far, when ``fit`` keeps the best."""


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _epoch_seed(seed: int, epoch: int) -> int:
    return (seed * 1_000_003 + epoch * 7_919 + 12_345) % 2**31


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}


def _rng_states(device: torch.device) -> dict[str, Any]:
    """The global random states a loss may draw from (the online labeller draws its angles there)."""
    np_name, np_keys, *np_rest = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [np_name, torch.from_numpy(np_keys.astype(np.int64)), *np_rest],
        "python": [py_version, list(py_internal), py_gauss],
    }
    if device.type == "cuda":  # asking a CPU run would start CUDA for nothing
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_rng_states(states: Mapping[str, Any]) -> None:
    # the checkpoint is loaded onto the training device; generator states must be CPU byte tensors
    torch.set_rng_state(states["torch"].cpu())
    name, keys, *rest = states["numpy"]
    np.random.set_state((name, keys.cpu().numpy().astype(np.uint32), *rest))
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    cuda = states.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([c.cpu() for c in cuda])


class _FromBatch(Sampler[list[int]]):
    """An epoch's batches from number ``skip`` on. The earlier ones are still drawn, so the generator
    moves as in an unbroken epoch, but never loaded; ``before_first`` runs just before the first batch
    is handed out (after the DataLoader's own seed draw), where a resumed epoch restores its random
    states."""

    def __init__(self, batches: BatchSampler, *, skip: int, before_first: Callable[[], None] | None) -> None:
        self.batches, self.skip, self.before_first = batches, skip, before_first

    def __len__(self) -> int:
        return len(self.batches) - self.skip

    def __iter__(self) -> Iterator[list[int]]:
        it = iter(self.batches)
        for _ in range(self.skip):
            next(it)
        if self.before_first is not None:
            self.before_first()
        yield from it


def _save_atomic(state: dict[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def fit(
    model: nn.Module,
    train_ds: Dataset,
    *,
    loss_fn: LossFn,
    config: TrainConfig,
    seed: int,
    checkpoint_dir: Path | str | None,
    val_fn: Callable[[nn.Module], Mapping[str, float]] | None = None,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    progress: bool = True,
    sample_weights: Sequence[float] | np.ndarray | None = None,
    groups: Sequence[object] | np.ndarray | None = None,
    ema_keys: Sequence[str] = (),
    ema_alpha: float = 0.8,
    keep_best: str | None = None,
    hooks: TrainHooks | None = None,
    checkpoint_every_s: float | None = 600.0,
) -> list[dict[str, float]]:
    """Train ``model`` in place on ``train_ds`` (data-contract items) and return the per-epoch history.

    ``loss_fn(model, batch)`` gives the batch's scalar loss. ``val_fn(model)`` (optional) returns metrics
    merged into each epoch's record; for every name in ``ema_keys`` the record also gets ``<name>_ema``
    over the epochs so far. ``sample_weights`` switches shuffling to weighted resampling with
    replacement (the proxy's balanced sampler), ``len(train_ds)`` draws per epoch. ``groups`` (each
    item's group, e.g. its scene) makes an epoch one item per group instead (``OnePerGroup``, drawn by
    ``sample_weights`` within a group where given). ``on_epoch(record)``
    runs after each epoch's checkpoint is written (log metrics there). ``config.min_steps`` raises the
    epochs of a small training set until they hold that many gradient steps. ``keep_best`` (a metric of
    ``val_fn``, higher is better) leaves ``model`` with the weights of the epoch where it was highest, not
    the last; every record's ``best_epoch`` says which that is so far. ``hooks`` (``TrainHooks``) see
    every epoch, the loss every few steps and the epochs done, as they happen. Inside an epoch a
    checkpoint is written once ``checkpoint_every_s`` seconds have passed since the last (None: at
    epoch ends only), so a stop loses minutes, not an epoch; when it was written changes nothing trained
    (on CPU bit for bit; on a GPU as far as its kernels are deterministic).
    """
    n = len(train_ds)
    if n == 0:
        raise ValueError("fit: train_ds is empty")
    if sample_weights is not None and len(sample_weights) != n:
        raise ValueError(f"fit: {len(sample_weights)} sample_weights for {n} training items")
    if groups is not None and len(groups) != n:
        raise ValueError(f"fit: {len(groups)} groups for {n} training items")
    # the grouping is built once; each epoch only gives it that epoch's generator
    grouped = None if groups is None else OnePerGroup(groups, generator=torch.Generator(), weights=sample_weights)
    per_epoch = n if grouped is None else len(grouped)
    device = resolve_device(config.device)
    model.to(device)
    opt_cls = torch.optim.Adam if config.optimizer == "adam" else torch.optim.AdamW
    optimizer = opt_cls(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    # A lone last sample would give batch-norm a batch of one: drop it rather than crash.
    drop_last = per_epoch % config.batch_size == 1 and per_epoch > 1
    steps_per_epoch = per_epoch // config.batch_size if drop_last else math.ceil(per_epoch / config.batch_size)
    epochs = max(config.epochs, math.ceil(config.min_steps / max(1, steps_per_epoch)))
    validated = validation_epochs(nominal=config.epochs, actual=epochs)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=epochs * steps_per_epoch, eta_min=config.min_lr
    )
    history: list[dict[str, float]] = []
    start_epoch = 0
    partial: dict[str, Any] | None = None  # the epoch a checkpoint was written inside of, so far
    ckpt_path = None
    if checkpoint_dir is not None:
        ckpt_dir = Path(checkpoint_dir)
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        ckpt_path = ckpt_dir / CHECKPOINT_NAME
        if ckpt_path.exists():
            state = torch.load(ckpt_path, map_location=device, weights_only=True)
            identity = {"seed": seed, "config": config.to_dict(), "n_train": n}
            for key, want in identity.items():
                if state.get(key) != want:
                    raise ValueError(
                        f"fit: checkpoint {ckpt_path} was written with {key}={state.get(key)!r}, this run has "
                        f"{want!r}; use a fresh checkpoint_dir or the same settings"
                    )
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            history = [dict(r) for r in state["history"]]
            start_epoch = int(state["epoch"])
            partial = state.get("partial")
    best: dict[str, Any] | None = None
    best_path = None if ckpt_path is None else ckpt_path.with_name(BEST_NAME)
    if keep_best is not None and best_path is not None and best_path.exists() and start_epoch > 0:
        best = torch.load(best_path, map_location=device, weights_only=True)
    hooks = hooks or TrainHooks()
    if hooks.on_progress is not None:
        hooks.on_progress(start_epoch, epochs)
    window: list[float] = [] if partial is None else list(partial["window"])  # the losses since the last on_step
    last_saved = time.perf_counter()

    def checkpoint(epoch_done: int, partial_state: dict[str, Any] | None) -> None:
        assert ckpt_path is not None
        state = {
            "epoch": epoch_done,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "history": history,
            "seed": seed,
            "config": config.to_dict(),
            "n_train": n,
        }
        if partial_state is not None:
            state["partial"] = partial_state
        _save_atomic(state, ckpt_path)

    for epoch in range(start_epoch, epochs):
        # A dataset that draws its augmentation from (seed, epoch, index) must be told the epoch, or every
        # epoch trains on the same augmented copy of each sample.
        set_epoch = getattr(train_ds, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(epoch)
        seed_all(_epoch_seed(seed, epoch))
        gen = torch.Generator().manual_seed(_epoch_seed(seed, epoch))
        sampler: Sampler[int] | None = None
        if grouped is not None:
            grouped.generator = gen
            sampler = grouped
        elif sample_weights is not None:
            weights = torch.as_tensor(np.asarray(sample_weights, dtype=np.float64))
            sampler = WeightedRandomSampler(weights, num_samples=n, replacement=True, generator=gen)
        # The samplers a DataLoader would build for itself, built here so a resumed epoch can skip the
        # batches it already trained on; the generator draws in the same order either way.
        resumed = partial if epoch == start_epoch else None
        skip = 0 if resumed is None else int(resumed["step"])
        batches = BatchSampler(
            sampler if sampler is not None else RandomSampler(train_ds, generator=gen),
            batch_size=config.batch_size,
            drop_last=drop_last,
        )
        loader = DataLoader(
            train_ds,
            batch_sampler=_FromBatch(
                batches,
                skip=skip,
                before_first=None if resumed is None else lambda r=resumed: _set_rng_states(r["rng"]),
            ),
            generator=gen if sampler is None else None,
            num_workers=config.num_workers,
            pin_memory=device.type == "cuda",
        )
        model.train()
        losses: list[float] = [] if resumed is None else list(resumed["losses"])
        seen = 0 if resumed is None else int(resumed["seen"])
        t0 = time.perf_counter() - (0.0 if resumed is None else float(resumed["elapsed"]))
        # tqdm.auto's constructor calls iter() on an iterable and drops the iterator: with workers that
        # iterator already prefetches, drawing from ``gen`` before the real one (and a resumed epoch would
        # draw differently). Hand it the one real iterator; the dropped one's single seed draw is made here
        # so that a run without workers trains exactly as before.
        torch.empty((), dtype=torch.int64).random_(generator=loader.generator)
        bar = tqdm(
            iter(loader),
            desc=f"epoch {epoch + 1}/{epochs}",
            disable=not progress,
            leave=False,
            initial=skip,
            total=len(batches),
        )
        for step, batch in enumerate(bar, start=skip):
            batch = _to_device(batch, device)
            loss = loss_fn(model, batch)
            if not torch.isfinite(loss):
                raise RuntimeError(f"fit: loss is {float(loss)} at epoch {epoch}, step {step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            losses.append(float(loss.detach()))
            seen += int(batch["depth"].shape[0])
            window.append(losses[-1])
            global_step = epoch * steps_per_epoch + step + 1
            if hooks.on_step is not None and global_step % hooks.every == 0:
                hooks.on_step(global_step, float(np.mean(window)))
                window.clear()
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            now = time.perf_counter()
            if (
                ckpt_path is not None
                and checkpoint_every_s is not None
                and now - last_saved >= checkpoint_every_s
                and step + 1 < len(batches)
            ):
                checkpoint(
                    epoch,
                    {
                        "step": step + 1,
                        "losses": losses,
                        "seen": seen,
                        "elapsed": now - t0,
                        "window": window,
                        "rng": _rng_states(device),
                    },
                )
                last_saved = time.perf_counter()
        bar.close()
        elapsed = time.perf_counter() - t0
        record: dict[str, float] = {
            "epoch": float(epoch),
            "train_loss": float(np.mean(losses)),
            "lr": float(scheduler.get_last_lr()[0]),
            "train_samples_per_s": seen / elapsed if elapsed > 0 else float("nan"),
        }
        if val_fn is not None and epoch in validated:
            record.update({k: float(v) for k, v in val_fn(model).items()})
            model.train()
        for key in ema_keys:
            if key in record:
                past = [r[key] for r in history if key in r] + [record[key]]
                record[f"{key}_ema"] = ema(past, ema_alpha)[-1]
        if keep_best is not None and (val_fn is None or epoch in validated):
            if keep_best not in record:
                raise ValueError(
                    f"fit keep_best={keep_best!r}: the epoch's metrics have no such key; "
                    f"they have {', '.join(sorted(record))}"
                )
            if best is None or record[keep_best] > best["value"]:
                best = {
                    "epoch": epoch,
                    "value": float(record[keep_best]),
                    "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
                }
                if best_path is not None:
                    _save_atomic(best, best_path)
            record["best_epoch"] = float(best["epoch"])
        history.append(record)
        if ckpt_path is not None:
            checkpoint(epoch + 1, None)
            last_saved = time.perf_counter()
        if on_epoch is not None:
            on_epoch(dict(record))
        if hooks.on_epoch is not None:
            hooks.on_epoch(dict(record))
        if hooks.on_progress is not None:
            hooks.on_progress(epoch + 1, epochs)
        if progress:
            shown = ", ".join(f"{k}={v:.4g}" for k, v in record.items() if k != "epoch")
            tqdm.write(f"epoch {epoch + 1}/{epochs}: {shown}")
    model.eval()
    if best is not None:
        model.load_state_dict(best["model"])
    return history


def validation_epochs(*, nominal: int, actual: int) -> frozenset[int]:
    """The epochs (0-based) after which to validate: all ``actual`` ones when training runs its ``nominal``
    epochs; when a floor of steps stretches it, ``nominal`` of them, evenly spaced, the last included, so
    a teacher on 1% of the labels (150 short epochs) is judged as often as one on all of them (4), and
    its validation costs no more."""
    if actual <= nominal:
        return frozenset(range(actual))
    return frozenset(math.ceil((i + 1) * actual / nominal) - 1 for i in range(nominal))


def mean_loss(model: nn.Module, dataset: Dataset, loss_fn: LossFn, *, batch_size: int, seed: int) -> float:
    """Validation loss with its own fixed random draws, leaving the training RNG untouched."""
    device = next(model.parameters()).device
    total, count = 0.0, 0
    model.eval()
    with torch.random.fork_rng(devices=[]), torch.inference_mode():
        torch.manual_seed(seed)
        for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
            batch = _to_device(batch, device)
            b = int(batch["depth"].shape[0])
            total += float(loss_fn(model, batch)) * b
            count += b
    return total / max(count, 1)
