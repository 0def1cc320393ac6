"""Teacher, pseudo-labels, student, proxy and metrics, at smoke scale (the loop: test_training_loop.py).

The synthetic world: bars on a table. A grasp succeeds at a bar's centre with the fingers closing
across it; closing along the bar, or on the table, fails. An oriented bar detector (one fixed Conv2d in
the rotation wrapper) is the ground-truth proxy and a perfect teacher.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from grasping.learning.config import NetConfig
from grasping.learning.loop import fit
from grasping.learning.metrics import ema, evaluate_with_proxy, map_entropy
from grasping.learning.proxy import ProxyLoss, balanced_accuracy, balanced_weights, ranking_auc, success_labels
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
from grasping.learning.training import train_proxy, train_student, train_teacher
from grasping.nets import RotationNet
from tests.learning_rigs import SIZE, BarDetector, OracleProxy, item, make_attempts, make_scene, smoke

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def attempts() -> tuple[list, list]:
    return make_attempts(80, seed=0), make_attempts(48, seed=1)


@pytest.fixture(scope="module")
def teacher(attempts: tuple[list, list]) -> tuple[RotationNet, list[dict[str, float]]]:
    train, val = attempts
    return train_teacher(
        train,
        val_ds=val,
        proxy=OracleProxy(),
        net_config=NetConfig.preset("smoke"),
        train_config=smoke(),
        seed=0,
        progress=False,
    )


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
    loss = softmax3d_bce(
        extreme, slot=torch.tensor([0]), row=torch.tensor([0]), col=torch.tensor([0]), target=torch.tensor([0.0])
    )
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
        chance = np.mean(
            [float((oracle(x["depth"][None], x["angle_index"].reshape(1, 1)) > 0).float().mean()) for x in val]
        )
    torch.manual_seed(0)
    untrained = evaluate_with_proxy(
        RotationNet.from_config(NetConfig.preset("smoke")), oracle, val, batch_size=16, ban_radius_px=2
    )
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
    labels = pseudo_label(
        perfect, depths, angles_sampled=64, top_n=3, ban_radius_px=4, rng=np.random.default_rng(0), batch_size=3
    )
    assert len(labels) == 21
    assert [(lab.scene_index, lab.rank) for lab in labels] == [(i, r) for i in range(7) for r in range(3)]
    for i, (_, bars) in enumerate(scenes):
        mine = [lab for lab in labels if lab.scene_index == i]
        top = mine[0]
        # With all 64 angles the argmax is a bar centre, fingers across it (to a grid step: 2.8 degrees).
        assert any(
            abs(top.row - cr) <= 1.5
            and abs(top.col - cc) <= 1.5
            and min(abs(top.angle_index - k), 64 - abs(top.angle_index - k)) <= 1
            for (cr, cc), k in bars
        ), (top, bars)
        for a in range(3):
            for b in range(a):
                assert max(abs(mine[a].row - mine[b].row), abs(mine[a].col - mine[b].col)) > 4
        assert mine[0].score >= mine[1].score >= mine[2].score and 0 < mine[0].score <= 1
    # K sampled angles: every label's angle is one of its scene's K draws.
    labels = pseudo_label(
        perfect, depths, angles_sampled=4, top_n=2, ban_radius_px=4, rng=np.random.default_rng(11), batch_size=4
    )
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
    sets = pseudo_label_sets(
        model,
        depths,
        angle_orders=orders,
        angle_counts=[16, 1, 4],
        top_n=3,
        ban_radius_px=4,
        batch_size=4,
        chunk_size=5,
    )
    assert sorted(sets) == [1, 4, 16]
    for k in (1, 4, 16):
        for n in (1, 3):
            own = pseudo_label(
                model,
                depths,
                angles_sampled=k,
                top_n=n,
                ban_radius_px=4,
                batch_size=3,
                angle_sets=scene_angle_sets(ids, k, n_angles=64, seed=4),
            )
            shared = [lab for lab in sets[k] if lab.rank < n]
            assert [(a.scene_index, a.rank, a.row, a.col, a.angle_index) for a in own] == [
                (b.scene_index, b.rank, b.row, b.col, b.angle_index) for b in shared
            ], (k, n)
            np.testing.assert_allclose([a.score for a in own], [b.score for b in shared], rtol=1e-5)
    with pytest.raises(ValueError, match=r"angle_orders shape \(6, 4\) must be \(6, 16\)"):
        pseudo_label_sets(
            model, depths, angle_orders=orders[:, :4], angle_counts=[16], top_n=1, ban_radius_px=4, batch_size=4
        )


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
    val_ds = PseudoLabelDataset(
        val_depths, pseudo_label(model, val_depths, angles_sampled=16, top_n=1, ban_radius_px=2, rng=rng, batch_size=16)
    )
    student, history = train_student(
        student_ds,
        val_ds=val_ds,
        proxy=OracleProxy(),
        net_config=NetConfig.preset("smoke"),
        train_config=smoke(epochs=2),
        seed=1,
        progress=False,
    )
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
    data = [
        item(np.zeros((16, 16), np.float32), int(rng.integers(16)), int(rng.integers(16)), 0, float(rng.random() < 0.8))
        for _ in range(400)
    ]
    labels = success_labels(data)
    assert 0.75 < labels.mean() < 0.85
    drawn: list[float] = []
    proxy_loss = ProxyLoss()

    def recording_loss(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        drawn.extend(batch["success"].tolist())
        return proxy_loss(model, batch)

    net = RotationNet(nn.Conv2d(1, 1, 3, padding=1))
    fit(
        net,
        data,
        loss_fn=recording_loss,
        config=smoke("proxy", epochs=3),
        seed=0,
        checkpoint_dir=None,
        progress=False,
        sample_weights=balanced_weights(labels),
    )
    assert len(drawn) == 1200
    assert 0.45 < np.mean(drawn) < 0.55


def test_proxy_learns_the_right_grasp(attempts) -> None:
    train, val = attempts
    proxy, history = train_proxy(
        train,
        val_ds=val,
        net_config=NetConfig.preset("smoke", role="proxy"),
        train_config=smoke("proxy", epochs=4),
        seed=0,
        progress=False,
    )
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


def test_ranking_auc_is_the_share_of_success_failure_pairs_ranked_right_ties_half() -> None:
    rng = np.random.default_rng(3)
    probs = rng.integers(0, 6, 200) / 5.0  # many ties
    labels = (rng.random(200) < 0.3 + 0.5 * probs).astype(float)
    pos, neg = probs[labels > 0.5], probs[labels < 0.5]
    brute = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (len(pos) * len(neg))
    assert ranking_auc(probs, labels) == pytest.approx(brute)
    assert ranking_auc(np.array([0.1, 0.9]), np.array([0.0, 1.0])) == 1.0
    assert ranking_auc(np.array([0.9, 0.1]), np.array([0.0, 1.0])) == 0.0
    assert np.isnan(ranking_auc(np.array([0.2, 0.4]), np.ones(2)))
