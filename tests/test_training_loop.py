"""The training loop: resume from checkpoints, hooks and live metrics, persistence, presets, fresh
augmentation every epoch, the floor of steps and how often a stretched training is validated, keeping
the best epoch, at smoke scale.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from grasping.learning.config import NetConfig, TrainConfig
from grasping.learning.hooks import TrainHooks
from grasping.learning.loop import fit
from grasping.learning.persist import load_model, save_model
from grasping.learning.teacher import ImitationLoss
from grasping.nets import RotationNet
from tests.learning_rigs import item, smoke

torch.set_num_threads(1)


# --- the loop: resume, checkpoints, persistence ----------------------------------------------------


def tiny_net() -> RotationNet:
    backbone = nn.Sequential(nn.Conv2d(1, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 1, 3, padding=1))
    return RotationNet(backbone)


def noise_items(n: int) -> list:
    """``n`` training items of faint noise with random labels (seeded)."""
    rng = np.random.default_rng(0)
    return [
        item(
            (rng.random((16, 16)) * 0.03).astype(np.float32),
            int(rng.integers(16)),
            int(rng.integers(16)),
            int(rng.integers(64)),
            float(rng.random() < 0.5),
        )
        for _ in range(n)
    ]


def test_a_restarted_fit_continues_from_its_last_checkpoint(tmp_path: Path) -> None:
    data = noise_items(24)
    config = smoke(epochs=3, batch_size=4)
    torch.manual_seed(0)
    whole = tiny_net()
    full_history = fit(
        whole, data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path / "a", progress=False
    )

    class Crash(Exception):
        pass

    def crash_after_first(record: dict[str, float]) -> None:
        if record["epoch"] == 0:
            raise Crash

    torch.manual_seed(0)
    broken = tiny_net()
    with pytest.raises(Crash):
        fit(
            broken,
            data,
            loss_fn=ImitationLoss(),
            config=config,
            seed=7,
            checkpoint_dir=tmp_path / "b",
            progress=False,
            on_epoch=crash_after_first,
        )
    assert (tmp_path / "b" / "last.pt").exists()
    epochs_run: list[float] = []
    torch.manual_seed(123)  # a fresh process would start from other weights: the checkpoint wins
    resumed = tiny_net()
    history = fit(
        resumed,
        data,
        loss_fn=ImitationLoss(),
        config=config,
        seed=7,
        checkpoint_dir=tmp_path / "b",
        progress=False,
        on_epoch=lambda r: epochs_run.append(r["epoch"]),
    )
    assert epochs_run == [1.0, 2.0]
    assert [h["train_loss"] for h in history] == pytest.approx([h["train_loss"] for h in full_history])
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b)
    # Finished: a further call trains nothing and returns the same history.
    again = fit(
        tiny_net(),
        data,
        loss_fn=ImitationLoss(),
        config=config,
        seed=7,
        checkpoint_dir=tmp_path / "b",
        progress=False,
        on_epoch=lambda r: epochs_run.append(r["epoch"]),
    )
    assert epochs_run == [1.0, 2.0] and len(again) == 3
    with pytest.raises(ValueError, match="seed=7"):
        fit(
            tiny_net(),
            data,
            loss_fn=ImitationLoss(),
            config=config,
            seed=8,
            checkpoint_dir=tmp_path / "b",
            progress=False,
        )


@pytest.mark.parametrize(
    ("workers", "grouped", "stop_at", "left"),
    [(0, False, 9, [9, 10, 11, 12]), (2, True, 5, [5, 6, 7, 8, 9, 10])],
    ids=["in-process", "two-workers-one-per-group"],
)
def test_a_fit_stopped_inside_an_epoch_resumes_at_the_step_it_saved(
    tmp_path: Path, workers: int, grouped: bool, stop_at: int, left: list[int]
) -> None:
    """A long epoch (the online K = 64 student's is most of an hour here) must not be lost to a stop:
    the checkpoint inside it carries the batches done and the random states, so the resumed fit trains
    only the steps left and ends on the weights of an unbroken one. With workers, the loader prefetches
    (a second iterator built by the progress bar once drew from the epoch's generator before the real
    one); one per group draws lazily item by item, so a skipped batch must not move its draws."""
    n = 80 if grouped else 24  # in-process: 6 batches an epoch, 2 epochs; one per group: 40 scenes, 10 batches, 1 epoch
    data = noise_items(n)
    config = smoke(epochs=1 if grouped else 2, batch_size=4, num_workers=workers)
    groups = [i // 2 for i in range(n)] if grouped else None

    class Noisy(ImitationLoss):
        # a loss that draws from the global generator, as the online labeller draws its angles
        def __call__(self, model: nn.Module, batch: dict) -> torch.Tensor:
            return super().__call__(model, batch) * (1.0 + torch.rand(()))

    def run(directory: Path, steps: list[int], stop_at: int | None = None) -> RotationNet:
        def on_step(step: int, loss: float) -> None:
            if step == stop_at:
                raise _Crash
            steps.append(step)

        torch.manual_seed(0)
        net = tiny_net()
        # a checkpoint after every step but an epoch's last, and every step reported
        saving = {"checkpoint_every_s": 0.0, "hooks": TrainHooks(on_step=on_step, every=1)}
        fit(
            net,
            data,
            loss_fn=Noisy(),
            config=config,
            seed=7,
            checkpoint_dir=directory,
            groups=groups,
            progress=False,
            **saving,
        )
        return net

    unbroken = run(tmp_path / "a", [])
    first: list[int] = []
    with pytest.raises(_Crash):
        run(tmp_path / "b", first, stop_at=stop_at)  # inside an epoch: its last checkpoint is one step before
    assert first == list(range(1, stop_at))
    second: list[int] = []
    resumed = run(tmp_path / "b", second)
    assert second == left
    for a, b in zip(unbroken.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)


class _Crash(Exception):
    """A training run that stops after an epoch, its checkpoint written."""


def test_fit_tells_its_hooks_each_epoch_the_loss_every_few_steps_and_the_epochs_done(tmp_path: Path) -> None:
    from grasping.learning.hooks import TrainHooks

    data = noise_items(24)
    config = smoke(epochs=3, batch_size=4)  # 6 steps an epoch, 18 in all
    seen: dict[str, list] = {"epoch": [], "step": [], "progress": []}
    hooks = TrainHooks(
        on_epoch=lambda r: seen["epoch"].append(r["epoch"]),
        on_step=lambda step, loss: seen["step"].append((step, loss)),
        on_progress=lambda done, total: seen["progress"].append((done, total)),
        every=4,
    )

    def crash_after_second(record: dict[str, float]) -> None:
        if record["epoch"] == 1:
            raise _Crash

    torch.manual_seed(0)
    with pytest.raises(_Crash):
        fit(
            tiny_net(),
            data,
            loss_fn=ImitationLoss(),
            config=config,
            seed=7,
            checkpoint_dir=tmp_path,
            progress=False,
            on_epoch=crash_after_second,
            hooks=hooks,
        )
    assert seen["epoch"] == [0.0] and seen["progress"] == [(0, 3), (1, 3)]
    assert [s for s, _ in seen["step"]] == [4, 8, 12]  # global steps, every 4th, across the epoch boundary
    assert all(np.isfinite(loss) and loss > 0 for _, loss in seen["step"])
    # Resumed after the checkpointed epochs: the count starts there and the steps count on.
    seen.update(epoch=[], step=[], progress=[])
    history = fit(
        tiny_net(),
        data,
        loss_fn=ImitationLoss(),
        config=config,
        seed=7,
        checkpoint_dir=tmp_path,
        progress=False,
        hooks=hooks,
    )
    assert seen["epoch"] == [2.0] and seen["progress"] == [(2, 3), (3, 3)] and len(history) == 3
    assert [s for s, _ in seen["step"]] == [16]
    with pytest.raises(ValueError, match="every"):
        TrainHooks(every=0)


def test_a_training_step_logs_its_epochs_as_they_end_and_switches_system_metrics_on(tmp_path: Path) -> None:
    from grasping.live_training import STEP_LOSS, LiveTraining
    from tests.inline_ctx import InlineContext

    ctx = InlineContext(tmp_path / "live")
    live = LiveTraining(ctx, every=2)
    assert ctx.system_metrics
    hooks = live.hooks
    hooks.on_progress(0, 2)
    hooks.on_step(2, 0.5)
    hooks.on_epoch({"epoch": 0.0, "train_loss": 0.4, "val_loss": float("nan")})
    hooks.on_progress(1, 2)
    assert ctx.metrics == [({STEP_LOSS: 0.5}, 2), ({"epoch": 0.0, "train_loss": 0.4}, 0)]  # NaN left out
    assert ctx.progress == [(0, 2, "epoch"), (1, 2, "epoch")]
    # At the end only the epochs not logged as they ran (a resumed run's checkpointed ones) are logged.
    live.finish([{"epoch": 0.0, "train_loss": 0.4}, {"epoch": 1.0, "train_loss": 0.3}])
    assert ctx.metrics[2:] == [({"epoch": 1.0, "train_loss": 0.3}, 1)]


def test_a_saved_model_describes_itself(tmp_path: Path) -> None:
    config = NetConfig.preset("smoke", role="proxy")
    torch.manual_seed(0)
    net = RotationNet.from_config(config).eval()
    path = save_model(net, tmp_path / "proxy.pt", meta={"role": "proxy", "seed": 0})
    loaded = load_model(path)
    assert loaded.config == config and loaded.meta == {"role": "proxy", "seed": 0} and not loaded.training
    depth, angles = torch.rand(2, 1, 32, 32) * 0.05, torch.tensor([[3, 40], [0, 17]])
    with torch.no_grad():
        torch.testing.assert_close(loaded(depth, angles, 64), net(depth, angles, 64))
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_model(tmp_path / "missing.pt")


def test_train_config_validates_and_names_presets() -> None:
    with pytest.raises(ValueError, match="allowed: smoke, cpu, paper"):
        TrainConfig.preset("laptop")
    with pytest.raises(ValueError, match="TrainConfig.min_lr=0.1"):
        TrainConfig(min_lr=0.1)
    with pytest.raises(ValueError, match="TrainConfig.distant_min_steps=40"):
        TrainConfig(distant_min_steps=40)
    paper = TrainConfig.preset("paper")
    assert (paper.epochs, paper.batch_size, paper.lr, paper.min_lr, paper.weight_decay) == (30, 8, 1e-3, 2e-6, 1e-5)
    assert TrainConfig.preset("paper", role="proxy").batch_size == 16
    assert TrainConfig().ban_radius_px(338) == 10


def test_students_train_as_teachers_but_for_fewer_epochs_at_cpu_scale() -> None:
    """The cpu preset's epochs are the ones experiments/training_epochs.yaml chose by paired picks."""
    from dataclasses import replace

    from grasping.presets import CPU_STUDENT_EPOCHS, scale

    for name in ("smoke", "paper"):
        assert scale(name).student_train == scale(name).grasp_train
    cpu = scale("cpu")
    assert (cpu.grasp_train.epochs, cpu.student_train.epochs) == (8, CPU_STUDENT_EPOCHS) == (8, 4)
    assert replace(cpu.student_train, epochs=8) == cpu.grasp_train
    assert cpu.proxy_train.epochs == 4  # the proxy's key is every teacher's: it kept its epochs


def test_fit_gives_each_epoch_its_own_augmentation() -> None:
    """``fit`` tells the dataset the epoch, so a sample is augmented anew every epoch (it was not)."""
    from grasping.data import GraspTable
    from grasping.data.augment import AugmentConfig
    from grasping.data.torch_dataset import GraspDataset
    from grasping.geometry import Workspace
    from grasping.learning.loop import fit
    from grasping.types import Attempt

    rng = np.random.default_rng(0)
    attempts = [
        Attempt(
            scene_id=f"s{i}",
            depth_m=rng.uniform(0, 0.05, (32, 32)).astype(np.float32),
            row=16,
            col=16,
            angle_index=0,
            n_angles=64,
            success=True,
            source="human",
        )
        for i in range(4)
    ]
    table = GraspTable.from_attempts(attempts, workspace=Workspace(size_px=32), n_angles=64)
    ds = GraspDataset(table, n_angles=64, augment=AugmentConfig.preset("cpu"), seed=3)
    seen: dict[int, list[np.ndarray]] = {}
    model = nn.Conv2d(1, 1, 1)
    epoch = {"now": 0}

    def loss_fn(net: nn.Module, batch: dict) -> torch.Tensor:
        seen.setdefault(epoch["now"], []).append(batch["depth"].numpy().copy())
        return net(batch["depth"]).mean() * 0 + net.weight.sum() * 0 + 1.0

    def on_epoch(_record: dict) -> None:
        epoch["now"] += 1

    config = dataclasses.replace(TrainConfig.preset("smoke"), epochs=2, batch_size=4, num_workers=0)
    fit(model, ds, loss_fn=loss_fn, config=config, seed=0, checkpoint_dir=None, on_epoch=on_epoch, progress=False)
    first, second = (np.concatenate(seen[e]) for e in (0, 1))
    # the same four samples in both epochs (shuffled): compare them as sets of sums
    assert sorted(first.sum(axis=(1, 2, 3)).round(5)) != sorted(second.sum(axis=(1, 2, 3)).round(5))


def test_a_small_training_set_gets_the_epochs_of_its_floor_of_steps() -> None:
    """A teacher on a few labels trained a handful of steps; ``min_steps`` raises its epochs to hold them."""
    from grasping.learning.loop import fit

    class Tiny(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, i: int) -> dict:
            return {"depth": torch.full((1, 4, 4), float(i))}

    steps = []
    model = nn.Conv2d(1, 1, 1)

    def loss_fn(net: nn.Module, batch: dict) -> torch.Tensor:
        steps.append(1)
        return net(batch["depth"]).pow(2).mean()

    config = dataclasses.replace(TrainConfig.preset("smoke"), epochs=1, batch_size=2, min_steps=7)
    history = fit(model, Tiny(), loss_fn=loss_fn, config=config, seed=0, checkpoint_dir=None, progress=False)
    assert len(steps) == 8 and len(history) == 4  # 2 steps an epoch: 4 epochs hold the 7
    assert TrainConfig.preset("cpu").min_steps == 300 and TrainConfig.preset("cpu", role="proxy").min_steps == 0
    with pytest.raises(ValueError, match="min_steps=-1"):
        dataclasses.replace(config, min_steps=-1)


def test_a_stretched_training_is_validated_as_often_as_its_nominal_epochs() -> None:
    """A floor of steps stretched a 1%-label teacher to 150 epochs, each validated: the validation cost 37x
    that of training and its EMA had 150 points against the all-labels teacher's 4."""
    from grasping.learning.loop import fit, validation_epochs

    class Tiny(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, i: int) -> dict:
            return {"depth": torch.full((1, 4, 4), float(i))}

    calls = []

    def val_fn(net: nn.Module) -> dict:
        calls.append(1)
        return {"score": float(len(calls))}

    config = dataclasses.replace(TrainConfig.preset("smoke"), epochs=3, batch_size=2, min_steps=20)
    history = fit(
        nn.Conv2d(1, 1, 1),
        Tiny(),
        loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(),
        config=config,
        seed=0,
        checkpoint_dir=None,
        progress=False,
        val_fn=val_fn,
        ema_keys=("score",),
        keep_best="score",
    )
    assert len(history) == 10 and len(calls) == 3  # 10 epochs of 2 steps hold the 20; validated 3 times
    assert [int(r["epoch"]) for r in history if "score" in r] == [3, 6, 9]  # evenly, the last included
    assert history[-1]["score_ema"] == pytest.approx(0.8 * (0.8 * 1 + 0.2 * 2) + 0.2 * 3)  # over the 3 points
    assert validation_epochs(nominal=4, actual=4) == frozenset(range(4))
    assert validation_epochs(nominal=4, actual=150) == frozenset({37, 74, 112, 149})


def test_fit_keeps_the_epoch_with_the_best_validation_metric(tmp_path: Path) -> None:
    """A judge kept at its best: ``keep_best`` returns the weights of the best epoch, also after a resume."""
    from grasping.learning.loop import fit

    class Tiny(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, i: int) -> dict:
            return {"depth": torch.full((1, 4, 4), float(i + 1))}

    scripted = iter([0.5, 0.9, 0.7, 0.6])
    weights_after: list[torch.Tensor] = []

    def val_fn(net: nn.Module) -> dict:
        weights_after.append(net.weight.detach().clone())
        return {"score": next(scripted)}

    model = nn.Conv2d(1, 1, 1)
    config = dataclasses.replace(TrainConfig.preset("smoke"), epochs=4, batch_size=2, lr=0.1)
    history = fit(
        model,
        Tiny(),
        loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(),
        config=config,
        seed=0,
        checkpoint_dir=tmp_path,
        val_fn=val_fn,
        progress=False,
        keep_best="score",
    )
    assert [r["best_epoch"] for r in history] == [0, 1, 1, 1]
    assert torch.equal(model.weight, weights_after[1]) and not torch.equal(weights_after[1], weights_after[3])
    assert (tmp_path / "best.pt").exists()
    with pytest.raises(ValueError, match="keep_best='nope'"):
        fit(
            nn.Conv2d(1, 1, 1),
            Tiny(),
            loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(),
            config=config,
            seed=1,
            checkpoint_dir=None,
            val_fn=lambda net: {"score": 0.0},
            progress=False,
            keep_best="nope",
        )
