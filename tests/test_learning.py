"""Teacher, pseudo-labels, student, proxy, metrics and the training loop, at smoke scale.

The synthetic world: bars on a table. A grasp succeeds at a bar's centre with the fingers closing
across it; closing along the bar, or on the table, fails. An oriented bar detector (one fixed Conv2d in
the rotation wrapper) is the ground-truth proxy and a perfect teacher.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from grasping.geometry import AngleGrid, closing_axis_px
from grasping.learning.config import NetConfig, TrainConfig
from grasping.learning.metrics import ema, evaluate_with_proxy, map_entropy
from grasping.learning.persist import load_model, save_model
from grasping.learning.proxy import ProxyLoss, balanced_accuracy, balanced_weights, success_labels
from grasping.learning.pseudo_labels import (
    PseudoLabelDataset,
    pseudo_label,
    pseudo_label_sets,
    sample_angle_sets,
    scene_angle_orders,
    scene_angle_sets,
    stack_depths,
    top_n_with_ban,
)
from grasping.learning.teacher import (
    ImitationLoss,
    angle_distance,
    forward_pair,
    sample_distant_angles,
    softmax3d,
    softmax3d_bce,
)
from grasping.learning.training import fit, train_proxy, train_student, train_teacher
from grasping.nets import RotationNet

torch.set_num_threads(1)
SIZE, N_ANGLES, BAR = 64, 64, 17


# --- the synthetic world ---------------------------------------------------------------------------


def render_bar(centre: tuple[float, float], phi: float, height_m: float, *, length: int = BAR,
               width: int = 3, supersample: int = 4) -> np.ndarray:
    """A bar across which a grasp at angle ``phi`` closes (anti-aliased heightmap)."""
    r = (np.arange(SIZE * supersample) + 0.5) / supersample - 0.5
    rr, cc = np.meshgrid(r, r, indexing="ij")
    d_row, d_col = closing_axis_px(phi)
    dr, dc = rr - centre[0], cc - centre[1]
    inside = (np.abs(dr * d_col - dc * d_row) <= length / 2) & (np.abs(dr * d_row + dc * d_col) <= width / 2)
    return (inside.reshape(SIZE, supersample, SIZE, supersample).mean((1, 3)) * height_m).astype(np.float32)


def make_scene(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[tuple[float, float], int]]]:
    depth, bars = np.zeros((SIZE, SIZE), np.float32), []
    for _ in range(int(rng.integers(1, 4))):
        centre, k = tuple(rng.uniform(16, SIZE - 17, 2)), int(rng.integers(N_ANGLES))
        depth = np.maximum(depth, render_bar(centre, AngleGrid(N_ANGLES).angle(k), float(rng.uniform(0.02, 0.04))))
        bars.append((centre, k))
    return depth, bars


def item(depth: np.ndarray, row: int, col: int, k: int, success: float) -> dict[str, torch.Tensor]:
    return {
        "depth": torch.from_numpy(depth)[None],
        "row": torch.tensor(row, dtype=torch.int64),
        "col": torch.tensor(col, dtype=torch.int64),
        "angle_index": torch.tensor(k, dtype=torch.int64),
        "success": torch.tensor(success, dtype=torch.float32),
    }


def make_attempts(n: int, seed: int, p_success: float = 0.6) -> list[dict[str, torch.Tensor]]:
    """Labelled attempts (the data contract): successes across a bar, failures along it or on the table."""
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        depth, bars = make_scene(rng)
        (cr, cc), k = bars[0]
        u = rng.random()
        if u < p_success:
            items.append(item(depth, round(cr), round(cc), k, 1.0))
        elif u < (1 + p_success) / 2:
            items.append(item(depth, round(cr), round(cc), (k + N_ANGLES // 2) % N_ANGLES, 0.0))
        else:
            free = np.argwhere(depth == 0)
            r, c = free[rng.integers(len(free))]
            items.append(item(depth, int(r), int(c), int(rng.integers(N_ANGLES)), 0.0))
    return items


class BarDetector(nn.Module):
    """One fixed oriented Conv2d: high on bars lying along the row axis (grasp angle 0)."""

    def __init__(self, length: int = BAR, width: int = 3) -> None:
        super().__init__()
        side = length + 4
        self.conv = nn.Conv2d(1, 1, side, padding=side // 2, bias=False)
        k = torch.zeros(side, side)
        c, hw, hl = side // 2, width // 2, length // 2
        k[c - hl : c + hl + 1, c - hw : c + hw + 1] = 1.0
        k[c - hl : c + hl + 1, c - hw - 3 : c - hw] = -0.5
        k[c - hl : c + hl + 1, c + hw + 1 : c + hw + 4] = -0.5
        with torch.no_grad():
            self.conv.weight.copy_((k - k.mean())[None, None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class OracleProxy(nn.Module):
    """The ground-truth affordance: the bar detector's response minus a threshold, as logits."""

    def __init__(self, threshold: float = 40.0) -> None:
        super().__init__()
        self.net = RotationNet(BarDetector(), depth_mean_m=0.0, depth_std_m=0.01)
        self.threshold = threshold

    def forward(self, depth: torch.Tensor, angles: torch.Tensor, n_angles: int = 64) -> torch.Tensor:
        return self.net(depth, angles, n_angles) - self.threshold


def smoke(role: str = "grasp", **changes: object) -> TrainConfig:
    return dataclasses.replace(TrainConfig.preset("smoke", role=role), **changes)


@pytest.fixture(scope="module")
def attempts() -> tuple[list, list]:
    return make_attempts(80, seed=0), make_attempts(48, seed=1)


@pytest.fixture(scope="module")
def teacher(attempts: tuple[list, list]) -> tuple[RotationNet, list[dict[str, float]]]:
    train, val = attempts
    return train_teacher(train, val_ds=val, proxy=OracleProxy(), net_config=NetConfig.preset("smoke"),
                         train_config=smoke(), seed=0, progress=False)


# --- algorithm 1: teacher --------------------------------------------------------------------------


def test_distant_angles_are_far_uniform_and_wrap_around() -> None:
    gen = torch.Generator().manual_seed(0)
    labelled = torch.full((20000,), 2)
    far = sample_distant_angles(labelled, n_angles=64, min_steps=11, wrap=True, generator=gen)
    dist = angle_distance(far, labelled, n_angles=64, wrap=True)
    assert int(dist.min()) >= 11
    counts = torch.bincount(far, minlength=64)
    allowed = counts > 0
    assert int(allowed.sum()) == 64 - 21  # 11..32 steps either way: 43 indices
    assert allowed[13] and not allowed[12] and allowed[55] and not allowed[56]  # 56 is 10 steps from 2 round 63->0
    assert float(counts[allowed].float().std() / counts[allowed].float().mean()) < 0.1
    no_wrap = sample_distant_angles(labelled, n_angles=64, min_steps=11, wrap=False, generator=gen)
    assert int((no_wrap - 2).abs().min()) >= 11 and bool((no_wrap >= 56).any())  # not near 2 unless wrapped


def test_softmax3d_is_one_distribution_and_its_bce_matches_the_naive_formula() -> None:
    scores = torch.randn(3, 2, 5, 7)
    probs = softmax3d(scores)
    torch.testing.assert_close(probs.sum((1, 2, 3)), torch.ones(3))
    slot, row, col = torch.tensor([0, 1, 0]), torch.tensor([1, 4, 0]), torch.tensor([6, 2, 3])
    target = torch.tensor([1.0, 0.0, 1.0])
    p = probs[torch.arange(3), slot, row, col]
    naive = torch.nn.functional.binary_cross_entropy(p, target)
    torch.testing.assert_close(softmax3d_bce(scores, slot=slot, row=row, col=col, target=target), naive)
    # Log space stays finite where the naive form would take log(0).
    extreme = torch.zeros(1, 2, 4, 4)
    extreme[0, 0, 0, 0] = 200.0
    loss = softmax3d_bce(extreme, slot=torch.tensor([0]), row=torch.tensor([0]), col=torch.tensor([0]),
                         target=torch.tensor([0.0]))
    assert torch.isfinite(loss) and float(loss) > 150


def test_forward_pair_scores_the_labelled_and_one_distant_angle() -> None:
    net = RotationNet.from_config(NetConfig.preset("smoke")).eval()
    depth = torch.rand(4, 1, 32, 32) * 0.05
    angle = torch.tensor([0, 10, 33, 63])
    with torch.no_grad():
        pair, distant = forward_pair(net, depth, angle)
        alone = net(depth, angle[:, None], 64)[:, 0]
        other = net(depth, distant[:, None], 64)[:, 0]
    assert pair.shape == (4, 2, 32, 32)
    torch.testing.assert_close(pair[:, 0], alone, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(pair[:, 1], other, rtol=1e-4, atol=1e-4)
    assert int(angle_distance(distant, angle, n_angles=64).min()) >= 11


def test_teacher_overfits_a_small_batch(attempts: tuple[list, list]) -> None:
    torch.manual_seed(0)
    batch = torch.utils.data.default_collate(attempts[0][:8])
    net = RotationNet.from_config(NetConfig.preset("smoke"))
    loss_fn = ImitationLoss()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = loss_fn(net, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.3 * losses[0], losses[::5]
    net.eval()
    with torch.no_grad():
        maps = net(batch["depth"], batch["angle_index"][:, None], 64)[:, 0]
    # Memorised: the argmax sits on the labelled grasp (FPN scores at 1/4 resolution, so within 3 px;
    # a random map would land there 1 time in 80).
    misses = []
    for b in range(8):
        if batch["success"][b] == 1:
            r, c = divmod(int(maps[b].argmax()), SIZE)
            misses.append(max(abs(r - int(batch["row"][b])), abs(c - int(batch["col"][b]))))
    assert np.mean(np.array(misses) <= 3) >= 0.8, misses


def test_teacher_proxy_success_rises_above_chance(teacher, attempts) -> None:
    model, history = teacher
    train, val = attempts
    assert [h["epoch"] for h in history] == [0.0, 1.0, 2.0]
    oracle = OracleProxy()
    with torch.no_grad():  # a uniformly random pixel at the given angle succeeds this often
        chance = np.mean([float((oracle(x["depth"][None], x["angle_index"].reshape(1, 1)) > 0).float().mean())
                          for x in val])
    torch.manual_seed(0)
    untrained = evaluate_with_proxy(RotationNet.from_config(NetConfig.preset("smoke")), oracle, val,
                                    batch_size=16, ban_radius_px=2)
    final = history[-1]
    assert chance < 0.05
    assert final["proxy_success_rate"] >= chance + 0.2, (chance, final)
    assert final["proxy_success_rate"] > untrained["proxy_success_rate"] + 0.1, (untrained, final)
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    rates = [h["proxy_success_rate"] for h in history]
    assert [h["proxy_success_rate_ema"] for h in history] == pytest.approx(ema(rates, 0.8))
    assert final["proxy_success_ci_low"] <= final["proxy_success_rate"] <= final["proxy_success_ci_high"]
    assert final["top5_rate"] <= final["top5_any_rate"] and final["proxy_success_rate"] <= final["top5_any_rate"]
    assert final["entropy"] < untrained["entropy"]  # learning concentrates the map


# --- algorithm 2: pseudo-labels and the student ----------------------------------------------------


def test_top_n_ban_skips_the_window_around_each_pick() -> None:
    scores = torch.zeros(1, 2, 20, 20)
    scores[0, 0, 5, 5] = 10.0
    scores[0, 1, 6, 7] = 9.0  # inside the first pick's window (other angle): banned
    scores[0, 1, 15, 3] = 8.0
    scores[0, 0, 5, 9] = 7.0  # 4 columns away: outside a radius-3 window
    slot, row, col, value = top_n_with_ban(scores, top_n=3, ban_radius_px=3)
    assert [(int(s), int(r), int(c)) for s, r, c in zip(slot[0], row[0], col[0])] == [(0, 5, 5), (1, 15, 3), (0, 5, 9)]
    assert value[0].tolist() == [10.0, 8.0, 7.0]
    _, _, _, value = top_n_with_ban(scores[:, :, :4, :4], top_n=2, ban_radius_px=5)
    assert torch.isinf(value[0, 1])  # nothing left after one ban


def test_pseudo_labels_shapes_angles_and_ban() -> None:
    rng = np.random.default_rng(5)
    scenes = [make_scene(rng) for _ in range(7)]
    depths = np.stack([d for d, _ in scenes])
    perfect = RotationNet(BarDetector(), depth_mean_m=0.0, depth_std_m=0.01)
    labels = pseudo_label(perfect, depths, angles_sampled=64, top_n=3, ban_radius_px=4,
                          rng=np.random.default_rng(0), batch_size=3)
    assert len(labels) == 21
    assert [(lab.scene_index, lab.rank) for lab in labels] == [(i, r) for i in range(7) for r in range(3)]
    for i, (_, bars) in enumerate(scenes):
        mine = [lab for lab in labels if lab.scene_index == i]
        top = mine[0]
        # With all 64 angles the argmax is a bar centre, fingers across it (to a grid step: 2.8 degrees).
        assert any(abs(top.row - cr) <= 1.5 and abs(top.col - cc) <= 1.5 and min(abs(top.angle_index - k), 64 - abs(top.angle_index - k)) <= 1
                   for (cr, cc), k in bars), (top, bars)
        for a in range(3):
            for b in range(a):
                assert max(abs(mine[a].row - mine[b].row), abs(mine[a].col - mine[b].col)) > 4
        assert mine[0].score >= mine[1].score >= mine[2].score and 0 < mine[0].score <= 1
    # K sampled angles: every label's angle is one of its scene's K draws.
    labels = pseudo_label(perfect, depths, angles_sampled=4, top_n=2, ban_radius_px=4,
                          rng=np.random.default_rng(11), batch_size=4)
    sets = sample_angle_sets(7, 4, n_angles=64, rng=np.random.default_rng(11))
    assert sets.shape == (7, 4) and all(len(set(row)) == 4 for row in sets)
    assert all(lab.angle_index in sets[lab.scene_index] for lab in labels)
    with pytest.raises(ValueError, match="angles_sampled=65"):
        pseudo_label(perfect, depths, angles_sampled=65, top_n=1, ban_radius_px=4, rng=rng, batch_size=4)


def test_one_pass_labels_every_angle_count_and_top_n_as_its_own_pass_would() -> None:
    """The K-angle sets are prefixes of one draw per scene, so a 16-angle top-3 pass gives each smaller
    K's labels (and each n's, as the first n ranks) exactly as their own passes do."""
    rng = np.random.default_rng(8)
    depths = np.stack([make_scene(rng)[0] for _ in range(6)])
    torch.manual_seed(3)
    model = RotationNet(BarDetector(), depth_mean_m=0.0, depth_std_m=0.01)
    ids = [f"scene-{i}" for i in range(6)]
    orders = scene_angle_orders(ids, 16, n_angles=64, seed=4)
    assert (scene_angle_sets(ids, 4, n_angles=64, seed=4) == np.sort(orders[:, :4], axis=1)).all()
    sets = pseudo_label_sets(model, depths, angle_orders=orders, angle_counts=[16, 1, 4], top_n=3, ban_radius_px=4,
                             batch_size=4, chunk_size=5)
    assert sorted(sets) == [1, 4, 16]
    for k in (1, 4, 16):
        for n in (1, 3):
            own = pseudo_label(model, depths, angles_sampled=k, top_n=n, ban_radius_px=4, batch_size=3,
                               angle_sets=scene_angle_sets(ids, k, n_angles=64, seed=4))
            shared = [lab for lab in sets[k] if lab.rank < n]
            assert [(a.scene_index, a.rank, a.row, a.col, a.angle_index) for a in own] == [
                (b.scene_index, b.rank, b.row, b.col, b.angle_index) for b in shared], (k, n)
            np.testing.assert_allclose([a.score for a in own], [b.score for b in shared], rtol=1e-5)
    with pytest.raises(ValueError, match=r"angle_orders shape \(6, 4\) must be \(6, 16\)"):
        pseudo_label_sets(model, depths, angle_orders=orders[:, :4], angle_counts=[16], top_n=1, ban_radius_px=4,
                          batch_size=4)


def test_student_trains_on_teacher_pseudo_labels(teacher, attempts) -> None:
    model, _ = teacher
    train, val = attempts
    rng = np.random.default_rng(3)
    unlabelled = np.stack([make_scene(rng)[0] for _ in range(24)])
    scenes = np.concatenate([stack_depths(train)[:24], unlabelled])  # labelled and unlabelled scenes
    labels = pseudo_label(model, scenes, angles_sampled=16, top_n=1, ban_radius_px=2, rng=rng, batch_size=16)
    assert len(labels) == len(scenes)
    student_ds = PseudoLabelDataset(scenes, labels)
    assert success_labels(student_ds).tolist() == [1.0] * len(scenes)
    val_depths = stack_depths(val)[:16]
    val_ds = PseudoLabelDataset(val_depths, pseudo_label(model, val_depths, angles_sampled=16, top_n=1,
                                                         ban_radius_px=2, rng=rng, batch_size=16))
    student, history = train_student(student_ds, val_ds=val_ds, proxy=OracleProxy(),
                                     net_config=NetConfig.preset("smoke"), train_config=smoke(epochs=2),
                                     seed=1, progress=False)
    assert len(history) == 2 and history[-1]["train_loss"] < history[0]["train_loss"]
    assert {"proxy_success_rate", "proxy_success_rate_ema", "entropy", "top5_rate"} <= set(history[-1])
    with pytest.raises(ValueError, match="pseudo-labels are successes"):
        train_student(train, net_config=NetConfig.preset("smoke"), train_config=smoke(), seed=0, progress=False)


# --- algorithm 3: the affordance proxy -------------------------------------------------------------


def test_balanced_weights_reproduce_the_released_code() -> None:
    y = np.array([1.0] * 7 + [0.0] * 3)
    w = balanced_weights(y)
    assert w[0] == pytest.approx(1 / 0.7) and w[-1] == pytest.approx(1 / 0.3)
    assert balanced_weights(np.ones(4)).tolist() == [1.0] * 4


def test_balanced_sampler_draws_successes_and_failures_equally(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    data = [item(np.zeros((16, 16), np.float32), int(rng.integers(16)), int(rng.integers(16)), 0,
                 float(rng.random() < 0.8)) for _ in range(400)]
    labels = success_labels(data)
    assert 0.75 < labels.mean() < 0.85
    drawn: list[float] = []
    proxy_loss = ProxyLoss()

    def recording_loss(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        drawn.extend(batch["success"].tolist())
        return proxy_loss(model, batch)

    net = RotationNet(nn.Conv2d(1, 1, 3, padding=1))
    fit(net, data, loss_fn=recording_loss, config=smoke("proxy", epochs=3), seed=0, checkpoint_dir=None,
        progress=False, sample_weights=balanced_weights(labels))
    assert len(drawn) == 1200
    assert 0.45 < np.mean(drawn) < 0.55


def test_proxy_learns_the_right_grasp(attempts) -> None:
    train, val = attempts
    proxy, history = train_proxy(train, val_ds=val, net_config=NetConfig.preset("smoke", role="proxy"),
                                 train_config=smoke("proxy", epochs=4), seed=0, progress=False)
    assert history[-1]["val_balanced_accuracy"] > 0.7, [h["val_balanced_accuracy"] for h in history]
    assert history[-1]["val_loss"] < history[0]["val_loss"]
    assert balanced_accuracy(proxy, val, batch_size=16) == pytest.approx(history[-1]["val_balanced_accuracy"])


# --- metrics ---------------------------------------------------------------------------------------


def test_ema_weights_the_past_by_alpha() -> None:
    assert ema([1.0, 0.0, 0.0]) == pytest.approx([1.0, 0.8, 0.64])
    assert ema([0.3] * 5, 0.8) == pytest.approx([0.3] * 5)
    assert ema([]) == []
    with pytest.raises(ValueError, match="alpha=1"):
        ema([1.0], 1.0)


def test_entropy_of_a_uniform_and_a_peaked_map() -> None:
    uniform = torch.zeros(1, 8, 8)
    assert float(map_entropy(uniform)[0]) == pytest.approx(math.log(64))
    peaked = torch.full((1, 8, 8), -1e4)
    peaked[0, 3, 3] = 0.0
    assert float(map_entropy(peaked)[0]) == pytest.approx(0.0, abs=1e-6)


# --- the loop: resume, checkpoints, persistence ----------------------------------------------------


def tiny_net() -> RotationNet:
    backbone = nn.Sequential(nn.Conv2d(1, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 1, 3, padding=1))
    return RotationNet(backbone)


def noise_items(n: int) -> list:
    """``n`` training items of faint noise with random labels (seeded)."""
    rng = np.random.default_rng(0)
    return [item((rng.random((16, 16)) * 0.03).astype(np.float32), int(rng.integers(16)), int(rng.integers(16)),
                 int(rng.integers(64)), float(rng.random() < 0.5)) for _ in range(n)]


def test_a_restarted_fit_continues_from_its_last_checkpoint(tmp_path: Path) -> None:
    data = noise_items(24)
    config = smoke(epochs=3, batch_size=4)
    torch.manual_seed(0)
    whole = tiny_net()
    full_history = fit(whole, data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path / "a",
                       progress=False)

    class Crash(Exception):
        pass

    def crash_after_first(record: dict[str, float]) -> None:
        if record["epoch"] == 0:
            raise Crash

    torch.manual_seed(0)
    broken = tiny_net()
    with pytest.raises(Crash):
        fit(broken, data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path / "b",
            progress=False, on_epoch=crash_after_first)
    assert (tmp_path / "b" / "last.pt").exists()
    epochs_run: list[float] = []
    torch.manual_seed(123)  # a fresh process would start from other weights: the checkpoint wins
    resumed = tiny_net()
    history = fit(resumed, data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path / "b",
                  progress=False, on_epoch=lambda r: epochs_run.append(r["epoch"]))
    assert epochs_run == [1.0, 2.0]
    assert [h["train_loss"] for h in history] == pytest.approx([h["train_loss"] for h in full_history])
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b)
    # Finished: a further call trains nothing and returns the same history.
    again = fit(tiny_net(), data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path / "b",
                progress=False, on_epoch=lambda r: epochs_run.append(r["epoch"]))
    assert epochs_run == [1.0, 2.0] and len(again) == 3
    with pytest.raises(ValueError, match="seed=7"):
        fit(tiny_net(), data, loss_fn=ImitationLoss(), config=config, seed=8, checkpoint_dir=tmp_path / "b",
            progress=False)


class _Crash(Exception):
    """A training run that stops after an epoch, its checkpoint written."""


def test_fit_tells_its_hooks_each_epoch_the_loss_every_few_steps_and_the_epochs_done(tmp_path: Path) -> None:
    from grasping.learning.hooks import TrainHooks

    data = noise_items(24)
    config = smoke(epochs=3, batch_size=4)  # 6 steps an epoch, 18 in all
    seen: dict[str, list] = {"epoch": [], "step": [], "progress": []}
    hooks = TrainHooks(on_epoch=lambda r: seen["epoch"].append(r["epoch"]),
                       on_step=lambda step, loss: seen["step"].append((step, loss)),
                       on_progress=lambda done, total: seen["progress"].append((done, total)), every=4)

    def crash_after_second(record: dict[str, float]) -> None:
        if record["epoch"] == 1:
            raise _Crash

    torch.manual_seed(0)
    with pytest.raises(_Crash):
        fit(tiny_net(), data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path, progress=False,
            on_epoch=crash_after_second, hooks=hooks)
    assert seen["epoch"] == [0.0] and seen["progress"] == [(0, 3), (1, 3)]
    assert [s for s, _ in seen["step"]] == [4, 8, 12]  # global steps, every 4th, across the epoch boundary
    assert all(np.isfinite(loss) and loss > 0 for _, loss in seen["step"])
    # Resumed after the checkpointed epochs: the count starts there and the steps count on.
    seen.update(epoch=[], step=[], progress=[])
    history = fit(tiny_net(), data, loss_fn=ImitationLoss(), config=config, seed=7, checkpoint_dir=tmp_path,
                  progress=False, hooks=hooks)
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
    from dataclasses import replace

    from grasping.presets import CPU_STUDENT_EPOCHS, scale

    for name in ("smoke", "paper"):
        assert scale(name).student_train == scale(name).grasp_train
    cpu = scale("cpu")
    assert (cpu.grasp_train.epochs, cpu.student_train.epochs) == (4, CPU_STUDENT_EPOCHS) == (4, 2)
    assert replace(cpu.student_train, epochs=4) == cpu.grasp_train


def test_fit_gives_each_epoch_its_own_augmentation() -> None:
    """``fit`` tells the dataset the epoch, so a sample is augmented anew every epoch (it was not)."""
    from grasping.data.augment import AugmentConfig
    from grasping.data.torch_dataset import GraspDataset
    from grasping.learning.training import fit
    from grasping.types import Attempt
    from grasping.data import GraspTable
    from grasping.geometry import Workspace

    rng = np.random.default_rng(0)
    attempts = [Attempt(scene_id=f"s{i}", depth_m=rng.uniform(0, 0.05, (32, 32)).astype(np.float32), row=16, col=16,
                        angle_index=0, n_angles=64, success=True, source="human") for i in range(4)]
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
    from grasping.learning.training import fit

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
    from grasping.learning.training import fit, validation_epochs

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
    history = fit(nn.Conv2d(1, 1, 1), Tiny(), loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(), config=config,
                  seed=0, checkpoint_dir=None, progress=False, val_fn=val_fn, ema_keys=("score",), keep_best="score")
    assert len(history) == 10 and len(calls) == 3  # 10 epochs of 2 steps hold the 20; validated 3 times
    assert [int(r["epoch"]) for r in history if "score" in r] == [3, 6, 9]  # evenly, the last included
    assert history[-1]["score_ema"] == pytest.approx(0.8 * (0.8 * 1 + 0.2 * 2) + 0.2 * 3)  # over the 3 points
    assert validation_epochs(nominal=4, actual=4) == frozenset(range(4))
    assert validation_epochs(nominal=4, actual=150) == frozenset({37, 74, 112, 149})


def test_fit_keeps_the_epoch_with_the_best_validation_metric(tmp_path: Path) -> None:
    """A judge kept at its best: ``keep_best`` returns the weights of the best epoch, also after a resume."""
    from grasping.learning.training import fit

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
    history = fit(model, Tiny(), loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(), config=config, seed=0,
                  checkpoint_dir=tmp_path, val_fn=val_fn, progress=False, keep_best="score")
    assert [r["best_epoch"] for r in history] == [0, 1, 1, 1]
    assert torch.equal(model.weight, weights_after[1]) and not torch.equal(weights_after[1], weights_after[3])
    assert (tmp_path / "best.pt").exists()
    with pytest.raises(ValueError, match="keep_best='nope'"):
        fit(nn.Conv2d(1, 1, 1), Tiny(), loss_fn=lambda net, b: net(b["depth"]).pow(2).mean(), config=config,
            seed=1, checkpoint_dir=None, val_fn=lambda net: {"score": 0.0}, progress=False, keep_best="nope")
