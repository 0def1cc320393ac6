"""Paired differences between models judged on the same banked bin states: a forest plot and its table.

``evaluate_in_sim`` in bank mode logs, for every pair of the models it judged, metrics
``paired/<first> vs <second>/<stat>``: ``diff`` (first - second), ``ci_low`` / ``ci_high`` (Newcombe's
paired interval), ``boot_ci_low`` / ``boot_ci_high`` (bootstrap over the labeller episodes the states
came from), ``mcnemar_p``, the discordant counts ``only_first`` / ``only_second``, ``n`` and ``mdd80``
(the smallest difference the bank detects at 80% power), and the proxy's difference of the same two models
on the validation scenes, ``proxy_<protocol>_<statistic>`` (protocol ``human`` or ``teacher``, the paper's;
statistic ``last`` epoch or the paper's ``ema``). One row per pair and evaluation run, with its verdict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ablations.trialrecord import TrialRecord
from matplotlib.figure import Figure

from dashboards.aggregate import Missing, Panel, setting
from dashboards.collect import EVALUATION, SweepData
from dashboards.figures import Rendered, to_png

TITLE = "Paired differences on banked bin states"
CAPTION = (
    "Difference in simulated success between two models that picked once from every state of the same bank "
    "(first - second), with Newcombe's 95% paired interval (thick) and a bootstrap over the labeller episodes the "
    "states came from (thin). Grey band: the smallest difference this bank detects with 80% power (McNemar, "
    "5% level); a true difference inside it may well go unseen. p: exact McNemar test on the discordant pairs."
)
PREFIX = "paired/"
PROXY_COLUMNS = {
    "proxy_human_last": "proxy, human angle, last epoch",
    "proxy_teacher_last": "proxy, teacher's angle (paper), last epoch",
    "proxy_human_ema": "proxy, human angle, EMA",
    "proxy_teacher_ema": "proxy, teacher's angle (paper), EMA",
}
"""The proxy's differences an evaluation logs for a pair, in the order the table shows them."""


@dataclass(frozen=True)
class PairedDiff:
    label: str
    """Which pair, in which evaluation run (its setting)."""
    diff: float
    low: float
    high: float
    boot_low: float
    boot_high: float
    p: float
    only_first: int
    only_second: int
    n: int
    mdd: float
    proxy: dict[str, float]
    """The proxy's difference first - second by ``PROXY_COLUMNS`` key, where the evaluation logged it."""

    @property
    def verdict(self) -> str:
        """What the paired interval says: which is higher, or that this bank cannot tell."""
        if self.low > 0:
            return "first higher"
        if self.high < 0:
            return "second higher"
        return "not resolved" + (
            f" (|difference| < {100 * self.mdd:.1f} pts unseen)" if math.isfinite(self.mdd) else ""
        )


def _pairs(t: TrialRecord) -> list[str]:
    return sorted({k[len(PREFIX) :].rsplit("/", 1)[0] for k in t.metrics if k.startswith(PREFIX)})


def paired_differences(data: SweepData) -> Panel | Missing:
    runs = [t for t in data.of_role(EVALUATION) if t.finished and _pairs(t)]
    if not runs:
        return Missing(
            "no finished simulated evaluation in bank mode (metrics paired/<first> vs <second>/diff, as "
            "evaluate_in_sim with mode: bank logs them)"
        )
    several = len({t.stage for t in runs}) > 1
    points = []
    for t in runs:
        where = setting(t.labels)
        for pair in _pairs(t):
            m = {k[len(PREFIX) + len(pair) + 1 :]: v for k, v in t.metrics.items() if k.startswith(f"{PREFIX}{pair}/")}
            if "diff" not in m:
                continue
            label = " ".join(x for x in ((f"{t.stage}:" if several else ""), where, pair.replace(" vs ", " - ")) if x)
            points.append(
                PairedDiff(
                    label=label,
                    diff=m["diff"],
                    low=m.get("ci_low", math.nan),
                    high=m.get("ci_high", math.nan),
                    boot_low=m.get("boot_ci_low", math.nan),
                    boot_high=m.get("boot_ci_high", math.nan),
                    p=m.get("mcnemar_p", math.nan),
                    only_first=int(m.get("only_first", 0)),
                    only_second=int(m.get("only_second", 0)),
                    n=int(m.get("n", 0)),
                    mdd=m.get("mdd80", math.nan),
                    proxy={k: m[k] for k in PROXY_COLUMNS if k in m},
                )
            )
    return Panel(points, [])


def figure(panel: Panel) -> Rendered:
    points: list[PairedDiff] = panel.points
    fig = Figure(figsize=(7.2, 1.3 + 0.5 * len(points)))
    ax = fig.add_subplot()
    ys = np.arange(len(points))[::-1]
    ax.axvline(0, color="black", linewidth=1)
    shown = False
    for y, p in zip(ys, points):
        if math.isfinite(p.mdd):  # this row's bank: what it could not have told from zero
            ax.fill_between([-p.mdd, p.mdd], y - 0.3, y + 0.3, color="#dddddd", zorder=0, linewidth=0)
            shown = True
        colour = "#1b9e77" if p.low > 0 else "#d95f02" if p.high < 0 else "#555555"
        ax.plot([p.boot_low, p.boot_high], [y, y], color=colour, linewidth=1)
        ax.plot([p.low, p.high], [y, y], color=colour, linewidth=4, solid_capstyle="butt")
        ax.plot([p.diff], [y], "o", color="white", markeredgecolor=colour, markersize=7)
        ax.annotate(
            f"{100 * p.diff:+.1f} pts" + (f", p={p.p:.2g}" if math.isfinite(p.p) else "") + f", n={p.n}",
            (max(p.high, p.boot_high), y),
            xytext=(6, 0),
            textcoords="offset points",
            va="center",
            fontsize=7,
        )
    ax.set_yticks(ys, [p.label for p in points], fontsize=8)
    ax.set_xlabel(
        "difference in success rate, first - second (95% intervals)"
        + ("; grey: smallest difference detectable with 80% power" if shown else ""),
        fontsize=8,
    )
    lim = max(
        [0.05] + [abs(v) for p in points for v in (p.low, p.high, p.boot_low, p.boot_high, p.mdd) if math.isfinite(v)]
    )
    ax.set_xlim(-1.15 * lim, 1.6 * lim)
    ax.set_ylim(-0.6, len(points) - 0.4)
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(TITLE)
    return Rendered(TITLE, to_png(fig), CAPTION)


def rows(panel: Panel) -> tuple[list[str], list[list[str]]]:
    """The verdict table: each pair's simulated paired difference (points), its verdict, and the proxy's
    difference of the same two models in each protocol and statistic that was logged."""
    points: list[PairedDiff] = panel.points
    proxies = [k for k in PROXY_COLUMNS if any(k in p.proxy for p in points)]
    columns = [
        "pair (first - second)",
        "states",
        "difference",
        "95% CI (Newcombe)",
        "95% CI (episode bootstrap)",
        "McNemar p",
        "only first / only second",
        "detectable at 80% power",
        "verdict",
        *(PROXY_COLUMNS[k] for k in proxies),
    ]

    def pts(v: float) -> str:
        return "" if not math.isfinite(v) else f"{100 * v:+.1f}"

    body = [
        [
            p.label,
            str(p.n),
            pts(p.diff),
            f"[{pts(p.low)}, {pts(p.high)}]",
            f"[{pts(p.boot_low)}, {pts(p.boot_high)}]",
            f"{p.p:.3g}",
            f"{p.only_first} / {p.only_second}",
            "" if not math.isfinite(p.mdd) else f"{100 * p.mdd:.1f}",
            p.verdict,
            *(pts(p.proxy.get(k, math.nan)) for k in proxies),
        ]
        for p in points
    ]
    return columns, body
