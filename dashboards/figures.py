"""Matplotlib figures of a sweep, as PNG bytes: success against a swept parameter, the simulated
evaluation's bars, and teacher vs student entropy; every rate with its 95% interval.

Figures are built on ``matplotlib.figure.Figure`` directly, never pyplot: no global state, no GUI
backend, nothing left open between reports.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure

from dashboards.aggregate import Estimate, Panel, Spread, sort_key

DPI = 110
_COLOURS = {"teacher": "#d95f02", "student": "#1b9e77"}
_CYCLE = ("#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666")


@dataclass(frozen=True)
class Rendered:
    """A figure ready for the page."""

    title: str
    png: bytes
    caption: str


def to_png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


def colour(series: str, index: int) -> str:
    return _COLOURS.get(series, _CYCLE[index % len(_CYCLE)])


def _yerr(points: Sequence[Estimate]) -> np.ndarray:
    return np.array([[p.rate - p.low for p in points], [p.high - p.rate for p in points]]).clip(min=0)


def success_vs(panel: Panel, *, title: str, xlabel: str, log2_x: bool = False, caption: str = "") -> Rendered:
    """One line per series with 95% intervals; series that do not vary with x are horizontal bands."""
    fig = Figure(figsize=(8.6, 4.0))
    ax = fig.add_subplot()
    series = list(dict.fromkeys(p.series for p in panel.points if p.x is not None))
    ticks: set[float] = set()
    for i, name in enumerate(series):
        pts = sorted((p for p in panel.points if p.series == name and p.x is not None), key=lambda p: sort_key(p.x))
        xs = [float(p.x) for p in pts]
        ticks.update(xs)
        ax.errorbar(
            xs, [p.rate for p in pts], yerr=_yerr(pts), marker="o", capsize=4, label=name, color=colour(name, i)
        )
        ema = [(x, p.ema) for x, p in zip(xs, pts) if p.ema is not None]
        if ema:  # one legend entry would be one per series twice over: the caption says what dotted is
            ax.plot(*zip(*ema), linestyle=":", color=colour(name, i), alpha=0.7)
    refs = [p for p in panel.points if p.x is None]
    for j, ref in enumerate(refs):
        c = colour(ref.series, len(series) + j)
        ax.axhline(ref.rate, color=c, linestyle="--", label=f"{ref.series} (does not vary)")
        ax.axhspan(ref.low, ref.high, color=c, alpha=0.12)
    if log2_x:
        ax.set_xscale("log", base=2)
    ax.set_xticks(sorted(ticks), [f"{t:g}" for t in sorted(ticks)])
    ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel("proxy success rate (last epoch, 95% CI)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    ax.set_title(title)
    return Rendered(title, to_png(fig), caption)


def bars(panel: Panel, *, title: str, ylabel: str, caption: str = "", rates: bool = True) -> Rendered:
    """Grouped bars: one group per setting (``x``), one bar per series, with error bars from ``low`` to
    ``high``; ``rates``: the points are ``Estimate`` (rate, 0..1), else ``Spread`` (mean)."""
    points: list[Estimate] | list[Spread] = panel.points
    groups = sorted({p.x for p in points})
    series = list(dict.fromkeys(p.series for p in points))
    at = {(p.series, p.x): p for p in points}
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(series))
    for i, name in enumerate(series):
        xs, ys, errs = [], [], []
        for g, group in enumerate(groups):
            p = at.get((name, group))
            if p is None:
                continue
            y = p.rate if rates else p.mean  # type: ignore[union-attr]
            xs.append(g + (i - (len(series) - 1) / 2) * width)
            ys.append(y)
            errs.append((max(0.0, y - p.low), max(0.0, p.high - y)))
        ax.bar(
            xs,
            ys,
            width=width * 0.95,
            yerr=np.array(errs).T if errs else None,
            capsize=4,
            label=name,
            color=colour(name, i),
        )
    tilt = len(groups) > 3
    ax.set_xticks(
        np.arange(len(groups)),
        [g or "(one setting)" for g in groups],
        rotation=20 if tilt else 0,
        ha="right" if tilt else "center",
        fontsize=8,
    )
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_ylabel(ylabel)
    if rates:
        ax.set_ylim(0, 1.02)
    ax.set_title(title)
    return Rendered(title, to_png(fig), caption)
