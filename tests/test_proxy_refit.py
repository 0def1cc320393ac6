"""The proxy refit with the policies' own picks (``grasping.proxy_refit``), run in-process at smoke scale on
a real bank, real picks of two networks in the pybullet cell and a real proxy."""

from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd
import pytest
import torch
from ablations.spec import SpecError, load_study

from grasping import studies
from grasping.learning.persist import load_model
from grasping.proxy_refit import HELDOUT_FILE, holdout_clusters
from grasping.sim import SimConfig
from grasping.sim.bank import collect_episode, number_states, write_bank
from tests.eval_rigs import model_bytes
from tests.inline_ctx import InlineContext, InlineUpstream


@pytest.fixture(scope="module")
def refit(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("refit")
    data = InlineContext(root / "data")
    up = {"data": data.as_upstream("data", studies.collect_sim_dataset(data, n_human=40, n_robot=40))}
    proxy = InlineContext(root / "proxy", upstreams=dict(up))
    up["proxy"] = proxy.as_upstream("proxy", studies.train_affordance(proxy, epochs=1))
    bank = InlineContext(root / "bank")
    up["bank"] = bank.as_upstream("bank", studies.bank_states(bank, n_states=12, stride=2))
    models = {}
    for i, name in enumerate(("teacher", "student")):
        (root / name / "model").mkdir(parents=True)
        (root / name / "model" / "model.pt").write_bytes(model_bytes(root, seed=i + 1, name=name))
        models[name] = InlineUpstream(stage=name, params={}, result={}, artifact_root=root / name)
    judged = InlineContext(root / "judged", upstreams={**up, **models})
    judged_result = studies.evaluate_in_sim(judged, mode="bank", models=("teacher", "student"), score_with_proxy=True)
    up["judged"] = judged.as_upstream("judged", judged_result)
    ctx = InlineContext(root / "refit", upstreams=dict(up))
    result = studies.refit_affordance(ctx, epochs=1, holdout=0.5)
    outcomes = pd.read_parquet(judged.artifact_root / "outcomes.parquet")
    return result, ctx, outcomes, up


def test_the_held_out_picks_are_whole_clusters_and_every_pick_is_used_once(refit):
    result, ctx, outcomes, _ = refit
    held = pd.read_parquet(ctx.artifact_root / HELDOUT_FILE)
    assert result["n_fitted_picks"] + result["n_heldout_picks"] == len(outcomes) == 24
    assert len(held) == result["n_heldout_picks"] > 0 and result["n_fitted_picks"] > 0
    fitted = outcomes[~outcomes.set_index(["model", "unit"]).index.isin(held.set_index(["model", "unit"]).index)]
    assert not set(fitted.cluster) & set(held.cluster)  # no held-out pick shares a bin with a fitted one
    assert result["n_heldout_clusters"] == held.cluster.nunique()
    # both models' picks of a state fall on the same side
    assert set(held.groupby("unit").model.nunique()) == {2}


def test_the_original_proxy_scores_the_rebuilt_heightmaps_as_the_evaluation_did(refit):
    """The states re-render exactly: the base proxy's probability at each held-out pick is the one the
    evaluation logged when the pick was made."""
    _, ctx, _, _ = refit
    held = pd.read_parquet(ctx.artifact_root / HELDOUT_FILE)
    np.testing.assert_allclose(held.base_prob, held.proxy_prob, atol=1e-5)
    assert not np.allclose(held.refit_prob, held.base_prob, atol=1e-3)  # the refit is another network


def test_the_refit_trains_on_the_dataset_and_the_fitted_picks_and_is_logged_as_a_proxy(refit):
    result, ctx, _, up = refit
    from grasping.step_data import dataset_and_splits, split_part

    table, splits = dataset_and_splits(InlineContext(ctx.root / "probe", upstreams={"data": up["data"]}))
    assert result["n_train"] == len(split_part(table, splits, "train")) + result["n_fitted_picks"]
    assert result["role"] == "proxy"
    for key in ("heldout_balanced_accuracy", "base_heldout_balanced_accuracy", "balanced_accuracy"):
        assert 0.0 <= result[key] <= 1.0
    net = load_model(ctx.artifact_root / "model" / "model.pt")
    assert sum(p.numel() for p in net.parameters()) > 0


def test_episode_picks_are_refused_naming_the_file(refit, tmp_path):
    _, _, outcomes, up = refit
    root = tmp_path / "judged"
    root.mkdir()
    outcomes.assign(mode="episodes").to_parquet(root / "outcomes.parquet")
    bad = {**up, "judged": InlineUpstream(stage="judged", params={}, result={}, artifact_root=root)}
    with pytest.raises(ValueError, match=r"judged: .*outcomes\.parquet holds no bank picks"):
        studies.refit_affordance(InlineContext(tmp_path / "ctx", upstreams=bad), epochs=1)


def test_a_bank_from_another_cell_is_refused(refit, tmp_path):
    _, _, _, up = refit
    other = SimConfig.preset("smoke", n_blocks=6)
    root = tmp_path / "bank"
    root.mkdir()
    states = number_states([collect_episode(config=other, seed=1, episode=0, stride=4)], 2)
    write_bank(root / "bank.parquet", states, config=other, seed=1, labeller="human")
    bad = {**up, "bank": InlineUpstream(stage="bank", params={}, result={}, artifact_root=root)}
    with pytest.raises(ValueError, match=r"refit_affordance bank: .*bank\.parquet was built in another cell"):
        studies.refit_affordance(InlineContext(tmp_path / "ctx", upstreams=bad), epochs=1)


def test_the_holdout_keeps_a_cluster_on_each_side():
    assert len(holdout_clusters([3, 5], holdout=0.99, seed=0)) == 1
    assert len(holdout_clusters([3, 5], holdout=0.01, seed=0)) == 1
    drawn = holdout_clusters(list(range(10)), holdout=0.5, seed=4)
    assert len(drawn) == 5 and drawn == holdout_clusters(list(range(10)), holdout=0.5, seed=4)
    with pytest.raises(ValueError, match="a split needs two"):
        holdout_clusters([7], holdout=0.5, seed=0)


STUDY = """\
name: refit
scale: smoke
stages:
  data: {step: grasping.studies:collect_sim_dataset, params: {n_human: 10, n_robot: 10}}
  proxy: {step: grasping.studies:train_affordance, needs: [data]}
  teacher: {step: grasping.studies:train_teacher, needs: [data, proxy], params: {label_fraction: 1.0}}
  bank: {step: grasping.studies:bank_states, params: {n_states: 20}}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, proxy, bank]
    params: {mode: bank, models: [teacher], score_with_proxy: true}
  refit:
    step: grasping.studies:refit_affordance
    needs: [data, proxy, bank, judged]
    params: {holdout: HOLDOUT}
"""


def test_a_study_with_the_refit_loads_and_a_holdout_outside_0_1_is_refused(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(textwrap.dedent(STUDY.replace("HOLDOUT", "0.5")))
    assert load_study(path).stages["refit"].needs
    path.write_text(textwrap.dedent(STUDY.replace("HOLDOUT", "1.0")))
    with pytest.raises(SpecError, match=r"stages\.refit\.params\.holdout"):
        load_study(path)


def test_the_refits_gain_has_an_interval_over_the_held_out_bins(refit):
    from grasping.proxy_refit import heldout_gain

    _, ctx, _, _ = refit
    held = pd.read_parquet(ctx.artifact_root / HELDOUT_FILE)
    gain = heldout_gain(held, n_boot=200)
    assert gain["bacc_gain_ci_low"] <= gain["bacc_gain"] <= gain["bacc_gain_ci_high"]
    assert gain["heldout_clusters"] == held.cluster.nunique()
    same = heldout_gain(held.assign(refit_prob=held.base_prob), n_boot=50)
    assert same["bacc_gain"] == same["bacc_gain_ci_low"] == same["bacc_gain_ci_high"] == 0.0
