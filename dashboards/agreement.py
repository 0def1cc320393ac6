"""How far the affordance proxy, which judges every ablation of the paper, can be trusted: its verdicts on
the picks a simulated evaluation executed against what the pybullet cell says happened (beyond the
paper, which took the proxy's 80% balanced accuracy on held-out picks as given).

``evaluate_in_sim`` with ``score_with_proxy: true`` logs, per evaluation run, ``proxy_balanced_accuracy``,
``proxy_accuracy``, ``proxy_mean_prob`` and ``proxy_picks`` over all its picks and the same with a
``<model>_`` prefix per judged model; the proxy's own training run gives its balanced accuracy on the
validation picks of the dataset, the number the other figures implicitly rely on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ablations.trialrecord import TrialRecord
from matplotlib.figure import Figure

from dashboards.aggregate import Estimate, Missing, Panel, model_names, pooled, setting
from dashboards.collect import EVALUATION, PROXY, SweepData
from dashboards.figures import Rendered, colour, to_png

TITLE = "Proxy agreement with simulated outcomes"
CAPTION = (
    "The affordance proxy's verdict (probability > 0.5) on every pick the simulated evaluation executed, against "
    "the pick's outcome in the pybullet cell: balanced accuracy (mean over runs; dashed line: chance), accuracy "
    "(pooled, 95% Wilson interval), and calibration: the proxy's mean probability next to the simulated success "
    "rate of the same picks. 'validation picks': the proxy's training run, on the dataset's held-out picks."
)
METRICS = ("balanced accuracy", "accuracy", "mean proxy P(success)", "simulated success rate")
ALL = "all picks"
VALIDATION = "validation picks"
_FIXED = {ALL: "#666666", VALIDATION: "#7570b3"}
_HATCHES = ("", "//", "..", "xx", "\\\\", "++")


@dataclass(frozen=True)
class Agreement:
    """The proxy against one set of picks, pooled over the runs (seeds) of one setting."""

    series: str
    """Whose picks: a model name, ``all picks``, or ``validation picks`` (the proxy's training run)."""
    balanced_accuracy: float
    """Mean over the runs (a balanced accuracy does not pool by counts)."""
    accuracy: Estimate | None
    """Share of picks the proxy called right, pooled by counts, with its Wilson interval."""
    mean_prob: float | None
    """The proxy's mean probability of success over the picks (weighted by picks)."""
    success: Estimate | None
    """Simulated success rate of the same picks."""
    picks: int
    runs: int


def _successes(t: TrialRecord, picks: int, prefix: str) -> int | None:
    """Simulated successes among the ``picks`` the proxy scored in run ``t``; None if they are other picks."""
    names = [prefix[:-1]] if prefix else model_names(t)
    attempts = [t.outputs.get(f"{m}_attempts") for m in names]
    if not all(isinstance(a, (int, float)) for a in attempts) or sum(attempts) != picks:
        return None
    return int(round(sum(t.metrics[f"{m}_success_rate"] * a for m, a in zip(names, attempts))))


def _pool(series: str, runs: list[TrialRecord], prefix: str) -> Agreement | None:
    rows = [
        t for t in runs if f"{prefix}proxy_balanced_accuracy" in t.metrics and t.metrics.get(f"{prefix}proxy_picks")
    ]
    if not rows:
        return None
    picks = [int(t.metrics[f"{prefix}proxy_picks"]) for t in rows]
    correct = [(int(round(t.metrics[f"{prefix}proxy_accuracy"] * n)), n) for t, n in zip(rows, picks)]
    counted = [_successes(t, n, prefix) for t, n in zip(rows, picks)]
    # the picks the proxy saw must be the picks counted, in every run, or there is no calibration bar
    successes = None if None in counted else [(c, n) for c, n in zip(counted, picks)]
    probs = [t.metrics.get(f"{prefix}proxy_mean_prob", math.nan) * n for t, n in zip(rows, picks)]
    return Agreement(
        series=series,
        balanced_accuracy=float(np.mean([t.metrics[f"{prefix}proxy_balanced_accuracy"] for t in rows])),
        accuracy=pooled(series=series, x="accuracy", counts=correct),
        mean_prob=float(np.sum(probs) / sum(picks)),
        success=None if successes is None else pooled(series=series, x="success", counts=successes),
        picks=sum(picks),
        runs=len(rows),
    )


def _validation(data: SweepData) -> Agreement | None:
    runs = [t for t in data.of_role(PROXY) if isinstance(t.outputs.get("balanced_accuracy"), (int, float))]
    runs = [t for t in runs if not math.isnan(t.outputs["balanced_accuracy"])]
    if not runs:
        return None
    counted = [t for t in runs if isinstance(t.outputs.get("accuracy"), (int, float)) and t.outputs.get("n_val")]
    accuracy = None
    if counted:
        counts = [(int(round(t.outputs["accuracy"] * t.outputs["n_val"])), int(t.outputs["n_val"])) for t in counted]
        accuracy = pooled(series=VALIDATION, x="accuracy", counts=counts)
    return Agreement(
        series=VALIDATION,
        balanced_accuracy=float(np.mean([t.outputs["balanced_accuracy"] for t in runs])),
        accuracy=accuracy,
        mean_prob=None,
        success=None,
        picks=sum(int(t.outputs.get("n_val", 0)) for t in runs),
        runs=len(runs),
    )


def proxy_agreement(data: SweepData) -> Panel | Missing:
    """One ``Agreement`` per judged model and (where it judged several) for all picks of each evaluation
    setting, then the proxy's validation figure."""
    runs = [t for t in data.of_role(EVALUATION) if "proxy_balanced_accuracy" in t.metrics]
    if not runs:
        return Missing(
            "no finished simulated evaluation scored its picks with the proxy (evaluate_in_sim with "
            "score_with_proxy: true logs proxy_balanced_accuracy)"
        )
    by_setting: dict[str, list[TrialRecord]] = {}
    for t in runs:
        by_setting.setdefault(setting(t.labels) or t.stage, []).append(t)
    points: list[Agreement] = []
    for label, members in sorted(by_setting.items()):
        suffix = f" [{label}]" if len(by_setting) > 1 else ""
        names = list(dict.fromkeys(n for t in members for n in model_names(t)))
        for name in names:
            point = _pool(name + suffix, members, f"{name}_")
            if point is not None:
                points.append(point)
        # with one model judged, its picks are all the picks: no second, identical bar
        point = _pool(ALL + suffix, members, "") if len(names) > 1 else None
        if point is not None:
            points.append(point)
    validation = _validation(data)
    notes = [] if validation else ["the proxy's training run has no balanced_accuracy result: no validation bar"]
    return Panel(points + ([validation] if validation else []), notes)


def _values(p: Agreement) -> list[tuple[float, float, float] | None]:
    """(value, low, high) per entry of ``METRICS``; None where the point has no such number."""

    def rate(e: Estimate | None) -> tuple[float, float, float] | None:
        return None if e is None else (e.rate, e.low, e.high)

    mean = None if p.mean_prob is None else (p.mean_prob, p.mean_prob, p.mean_prob)
    return [(p.balanced_accuracy,) * 3, rate(p.accuracy), mean, rate(p.success)]


def figure(panel: Panel) -> Rendered:
    """Grouped bars: one group per entry of ``METRICS``, one bar per set of picks."""
    points: list[Agreement] = panel.points
    fig = Figure(figsize=(7.2, 4.0))
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(points))
    # colour says the model, hatching the evaluation setting, so two settings of one model stay apart
    settings = list(dict.fromkeys(p.series.partition(" [")[2] for p in points))
    for i, p in enumerate(points):
        base, _, where = p.series.partition(" [")
        xs, ys, errs = [], [], []
        for g, value in enumerate(_values(p)):
            if value is None:
                continue
            xs.append(g + (i - (len(points) - 1) / 2) * width)
            ys.append(value[0])
            errs.append((max(0.0, value[0] - value[1]), max(0.0, value[2] - value[0])))
        ax.bar(
            xs,
            ys,
            width=width * 0.95,
            yerr=np.array(errs).T,
            capsize=3,
            label=f"{p.series} (n={p.picks})",
            color=_FIXED.get(base) or colour(base, i),
            hatch=_HATCHES[settings.index(where) % len(_HATCHES)],
            edgecolor="white",
        )
    ax.axhline(0.5, xmin=0.0, xmax=0.25, color="black", linestyle="--", linewidth=1)
    ax.set_xticks(np.arange(len(METRICS)), METRICS, fontsize=8)
    ax.set_ylim(0, 1.02)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    ax.set_title(TITLE)
    return Rendered(TITLE, to_png(fig), CAPTION)


def rows(panel: Panel) -> tuple[list[str], list[list[str]]]:
    columns = [
        "picks of",
        "balanced accuracy",
        "accuracy [95% CI]",
        "mean proxy P(success)",
        "simulated success [95% CI]",
        "picks",
        "runs",
    ]

    def est(e: Estimate | None) -> str:
        return "" if e is None else f"{e.rate:.3f} [{e.low:.3f}, {e.high:.3f}]"

    body = [
        [
            p.series,
            f"{p.balanced_accuracy:.3f}",
            est(p.accuracy),
            "" if p.mean_prob is None else f"{p.mean_prob:.3f}",
            est(p.success),
            str(p.picks),
            str(p.runs),
        ]
        for p in panel.points
    ]
    return columns, body
