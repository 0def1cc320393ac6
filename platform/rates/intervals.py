"""Confidence intervals and tests for success rates: independent picks (Wilson), picks clustered in
episodes (bootstrap over episodes), and two models paired on the same bin states (Newcombe, McNemar).

It depends on nothing but numpy: the science (``grasping``, through ``grasping.stats``) computes its
intervals with it and the report (``dashboards``) pools seeds with the same Wilson interval, without
the report importing the science.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (95% by default) of a binomial success rate.

    Assumes independent attempts with a fixed success probability, as the paper does.
    With no trials the interval is the whole of [0, 1].
    """
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"wilson_interval: need 0 <= successes ({successes}) <= trials ({trials})")
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


Z95 = 1.959963984540054
Z80_POWER = 0.8416212335729143
"""The normal quantile of 80% power (one-sided)."""


def cluster_bootstrap_interval(
    successes: Sequence[int], picks: Sequence[int], *, n_boot: int = 4000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile interval of a success rate whose picks come in clusters (the picks of one episode
    share a bin): whole clusters are resampled, so correlated picks count as the one bin they share.

    ``successes[i]`` and ``picks[i]`` are cluster ``i``'s counts; the rate is their ratio of sums."""
    s, n = np.asarray(successes, np.float64), np.asarray(picks, np.float64)
    if s.shape != n.shape or s.ndim != 1:
        raise ValueError(f"cluster_bootstrap_interval: successes {s.shape} and picks {n.shape} must be equal 1-d")
    if len(n) == 0 or n.sum() == 0:
        return (0.0, 1.0)
    return cluster_sums_interval(s, n, n_boot=n_boot, seed=seed, level=level)


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs ``b`` (first model only succeeded) and ``c``
    (second only) under Binomial(b + c, 1/2)."""
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact_p: discordant counts must be >= 0, got b={b}, c={c}")
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_interval(a: int, b: int, c: int, d: int, z: float = Z95) -> tuple[float, float]:
    """Newcombe's hybrid score interval (his method 10) of p1 - p2 for paired binary outcomes.

    ``a``: both succeeded, ``b``: only the first, ``c``: only the second, ``d``: neither. Built from the
    Wilson intervals of the two rates and the correlation of the pairs; stays inside [-1, 1]."""
    n = a + b + c + d
    if min(a, b, c, d) < 0:
        raise ValueError(f"paired_interval: counts must be >= 0, got {(a, b, c, d)}")
    if n == 0:
        return (-1.0, 1.0)
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    denom = math.sqrt((a + b) * (c + d) * (a + c) * (b + d))
    phi = (a * d - b * c) / denom if denom > 0 else 0.0
    delta = p1 - p2
    lo = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    hi = delta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return (max(-1.0, lo), min(1.0, hi))


def paired_mdd(n: int, discordant: float, *, z_alpha: float = Z95, z_power: float = Z80_POWER) -> float:
    """The smallest true difference |p1 - p2| that a paired comparison of ``n`` states detects with 80%
    power at a two-sided 5% level, when a share ``discordant`` of the pairs disagree (Connor 1987:
    n = (z_a sqrt(psi) + z_b sqrt(psi - delta^2))^2 / delta^2, solved for delta). NaN when no pair
    disagrees (the design cannot tell the models apart) or n is 0."""
    if n <= 0 or not 0 < discordant <= 1:
        return float("nan")
    psi = discordant

    def needed(delta: float) -> float:
        return (z_alpha * math.sqrt(psi) + z_power * math.sqrt(max(0.0, psi - delta * delta))) ** 2 / delta**2

    lo, hi = 1e-9, math.sqrt(psi)  # |delta| <= sqrt(psi) since delta^2 <= psi for any paired table
    if needed(hi) > n:
        return float("nan")  # not even the largest difference this discordance allows is detectable
    for _ in range(200):
        mid = (lo + hi) / 2
        if needed(mid) > n:
            lo = mid
        else:
            hi = mid
    return hi


def paired_bootstrap_interval(
    first: Sequence[bool],
    second: Sequence[bool],
    clusters: Sequence[int],
    *,
    n_boot: int = 4000,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile interval of the paired difference mean(first) - mean(second), resampling whole
    clusters (states banked from one labeller episode share a bin)."""
    x = np.asarray(first, np.float64) - np.asarray(second, np.float64)
    groups = np.asarray(clusters)
    if x.shape != groups.shape:
        raise ValueError("paired_bootstrap_interval: first, second and clusters must have one entry per pair")
    if len(x) == 0:
        return (-1.0, 1.0)
    ids, inverse = np.unique(groups, return_inverse=True)
    sums = np.bincount(inverse, weights=x, minlength=len(ids))
    counts = np.bincount(inverse, minlength=len(ids)).astype(np.float64)
    return cluster_sums_interval(sums, counts, n_boot=n_boot, seed=seed, level=level)


def cluster_sums_interval(
    sums: np.ndarray, counts: np.ndarray, *, n_boot: int, seed: int, level: float
) -> tuple[float, float]:
    """Percentile interval of sum(sums) / sum(counts) over clusters resampled with replacement."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(counts), size=(n_boot, len(counts)))
    totals = counts[draws].sum(1)
    ratios = sums[draws].sum(1) / np.maximum(totals, 1)
    alpha = (1 - level) / 2
    lo, hi = np.quantile(ratios, [alpha, 1 - alpha])
    return (float(lo), float(hi))
