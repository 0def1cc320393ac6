"""The statistics of the simulated evaluation, against cases worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grasping.evaluation import PickRecord
from grasping.sim_eval import model_summary, paired_summary
from grasping.stats import (
    Z80_POWER,
    Z95,
    cluster_bootstrap_interval,
    mcnemar_exact_p,
    paired_bootstrap_interval,
    paired_interval,
    paired_mdd,
    wilson_interval,
)


def test_mcnemar_exact_against_the_binomial_by_hand():
    # b = 2, c = 8: 2 * P(X <= 2 | n = 10, 1/2) = 2 * (1 + 10 + 45) / 1024
    assert mcnemar_exact_p(2, 8) == pytest.approx(112 / 1024)
    # b = 6, c = 2: 2 * (1 + 8 + 28) / 256
    assert mcnemar_exact_p(6, 2) == pytest.approx(74 / 256)
    assert mcnemar_exact_p(5, 5) == 1.0 and mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(0, 10) == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match="discordant"):
        mcnemar_exact_p(-1, 3)


def test_newcombe_paired_interval_by_hand():
    # 20 states: both succeed 10, only the first 6, only the second 2, neither 2.
    # p1 = 16/20 = 0.8, Wilson [0.58398, 0.91934]; p2 = 12/20 = 0.6, Wilson [0.38658, 0.78119];
    # phi = (10*2 - 6*2) / sqrt(16 * 4 * 12 * 8) = 8 / 78.384 = 0.10206
    # L = 0.2 - sqrt(0.21602^2 - 2 phi 0.21602 * 0.18119 + 0.18119^2) = -0.06740
    # U = 0.2 + sqrt(0.11934^2 - 2 phi 0.11934 * 0.21342 + 0.21342^2) = 0.43365
    lo, hi = paired_interval(10, 6, 2, 2)
    assert lo == pytest.approx(-0.067404, abs=1e-5) and hi == pytest.approx(0.433647, abs=1e-5)
    assert wilson_interval(16, 20)[0] == pytest.approx(0.583983, abs=1e-5)
    # one discordant pair of 20: the interval holds 0 and leans the way of the pair
    lo, hi = paired_interval(10, 1, 0, 9)
    assert lo < 0 < hi and hi > -lo
    assert paired_interval(0, 0, 0, 0) == (-1.0, 1.0)


def test_minimal_detectable_difference_solves_connors_formula():
    n, psi = 1000, 0.2
    delta = paired_mdd(n, psi)
    # plug it back: the sample size Connor's formula asks for at this delta is n
    needed = (Z95 * math.sqrt(psi) + Z80_POWER * math.sqrt(psi - delta**2)) ** 2 / delta**2
    assert needed == pytest.approx(n, rel=1e-6)
    # about (1.96 + 0.84) * sqrt(psi / n) = 0.0396, a little less since sqrt(psi - delta^2) < sqrt(psi)
    assert 0.035 < delta < 0.0396
    assert paired_mdd(4000, psi) < delta  # a bigger bank sees smaller differences
    assert paired_mdd(n, 0.4) > delta  # more disagreement, more noise
    assert math.isnan(paired_mdd(n, 0.0)) and math.isnan(paired_mdd(0, 0.2))


def test_cluster_bootstrap_widens_with_correlated_picks():
    # 100 episodes of 10 picks: independent picks give about the Wilson width; whole episodes that
    # succeed or fail together carry the information of 100 picks, not 1 000.
    rng = np.random.default_rng(0)
    independent = rng.binomial(10, 0.6, size=100)
    lo, hi = cluster_bootstrap_interval(independent, [10] * 100)
    wlo, whi = wilson_interval(int(independent.sum()), 1000)
    assert (hi - lo) == pytest.approx(whi - wlo, rel=0.25)
    correlated = 10 * rng.binomial(1, 0.6, size=100)
    clo, chi = cluster_bootstrap_interval(correlated, [10] * 100)
    assert (chi - clo) > 2.5 * (whi - wlo)
    assert cluster_bootstrap_interval([], []) == (0.0, 1.0)


def _records(model: str, outcomes: list[bool], clusters: list[int]) -> list[PickRecord]:
    return [
        PickRecord(
            model=model,
            mode="bank",
            unit=i,
            cluster=c,
            pick=0,
            row=0,
            col=0,
            angle_index=0,
            n_angles=16,
            score=0.0,
            success=s,
            proxy_prob=float("nan"),
            policy_s=0.0,
            sim_s=0.0,
        )
        for i, (s, c) in enumerate(zip(outcomes, clusters))
    ]


def test_paired_summary_counts_the_table():
    first = [True] * 10 + [True] * 6 + [False] * 2 + [False] * 2
    second = [True] * 10 + [False] * 6 + [True] * 2 + [False] * 2
    clusters = [i // 4 for i in range(20)]
    out = paired_summary(_records("student", first, clusters), _records("teacher", second, clusters))
    assert (out["both"], out["only_first"], out["only_second"], out["neither"]) == (10, 6, 2, 2)
    assert out["diff"] == pytest.approx(0.2)
    assert (out["ci_low"], out["ci_high"]) == pytest.approx(paired_interval(10, 6, 2, 2))
    assert out["mcnemar_p"] == pytest.approx(74 / 256)
    assert out["mdd80"] == pytest.approx(paired_mdd(20, 8 / 20))
    assert out["boot_ci_low"] <= 0.2 <= out["boot_ci_high"]
    with pytest.raises(ValueError, match="different states"):
        paired_summary(_records("a", first, clusters), _records("b", second[:-1], clusters[:-1]))
    summary = model_summary(_records("student", first, clusters))
    assert summary["picks"] == 20 and summary["success_rate"] == pytest.approx(0.8)
    assert summary["clusters"] == 5 and summary["ci_low"] == pytest.approx(wilson_interval(16, 20)[0])


def test_paired_bootstrap_of_identical_models_is_zero():
    same = [True, False, True, True]
    assert paired_bootstrap_interval(same, same, [0, 0, 1, 1]) == (0.0, 0.0)
