"""``ablations report SWEEP``: the sweep's runs -> figures and tables -> one HTML page, logged to the
sweep's parent run as ``report/<sweep>.html``.

What a sweep has no data for is not drawn, and the page says what is missing in its place; a sweep
with no runs still gets a page that says so.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ablations.plan import format_value
from ablations.track import STEP_SECONDS
from mlflow.exceptions import MlflowException

from dashboards import aggregate, agreement, figures, paired
from dashboards.aggregate import Estimate, Missing, Panel, Spread
from dashboards.collect import SweepData, collect_sweep
from dashboards.html import Item, TableData, page

ARTIFACT_DIR = "report"
# (swept parameter, title, x axis, log2 x): the paper's ablations of the teacher-student pipeline.
SWEPT = (
    ("label_fraction", "Proxy success vs label fraction", "fraction of the human labels (log2)", True),
    ("angles_sampled", "Proxy success vs angles sampled", "angles sampled by the teacher per scene (log2)", True),
    ("top_n", "Proxy success vs labels per scene (top-n)", "pseudo-labels per scene (top-n)", False),
)
TITLE_SIM = "Simulated evaluation: teacher vs student"
TITLE_ENTROPY = "Entropy of teacher and student maps"
CAPTION_PROXY = (
    "Proxy success rate at the last epoch on the human-labelled validation scenes, seeds pooled, 95% Wilson "
    "intervals; teachers at the human-labelled angles, students there and 'at the teacher's angles' (the paper's "
    "protocol: the angle the teacher chose among the K it sampled); dotted, same colour: the paper's EMA "
    "(alpha 0.8) of that series, mean over seeds; dashed bands: "
    "runs that do not depend on the swept value."
)
CAPTION_SIM = (
    "Share of successful picks in the pybullet cell, every model of a run on the same episodes (or the same "
    "banked bin states), seeds pooled, 95% Wilson intervals (they take picks as independent; the tables of "
    "each run give the episode-bootstrap interval too)."
)
CAPTION_ENTROPY = (
    "Entropy of the softmax of each model's map at the labelled angle on the validation scenes (last "
    "epoch); lower is more confident. Error bars: smallest and largest run."
)


@dataclass(frozen=True)
class ReportOutcome:
    """Where the page is and what it holds."""

    path: Path
    drawn: list[str]
    """Titles of the figures on the page, in order."""
    missing: dict[str, str]
    """Title -> why it is not drawn."""
    warnings: list[str] = field(default_factory=list)
    parent_run_id: str = ""
    artifact: str | None = None
    """Artifact path on the parent run, when logged."""
    figure_files: list[Path] = field(default_factory=list)
    """PNG files of the drawn figures, when asked for (``figures_dir``)."""
    verdicts: TableData | None = None
    """The paired differences' table (each pair's verdict and the proxy's differences), when there is one."""


def _f(value: float | None, digits: int = 3) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _rate_rows(points: list[Estimate], *, x_name: str, ema: bool = True) -> tuple[list[str], list[list[str]]]:
    columns = ["series", x_name, "success rate", "95% CI", "successes / n", "runs", *(["EMA (mean)"] if ema else [])]
    rows = [
        [
            p.series,
            "(all)" if p.x is None else format_value(p.x),
            _f(p.rate),
            f"{_f(p.low)}-{_f(p.high)}",
            f"{p.successes} / {p.trials}",
            str(p.runs),
            *([_f(p.ema)] if ema else []),
        ]
        for p in points
    ]
    return columns, rows


def _entropy_rows(points: list[Spread]) -> tuple[list[str], list[list[str]]]:
    columns = ["model", "setting", "entropy (nats, mean)", "min-max over runs", "runs"]
    return columns, [
        [p.series, p.x or "(one setting)", _f(p.mean), f"{_f(p.low)}-{_f(p.high)}", str(p.runs)] for p in points
    ]


def _item(
    title: str,
    panel: Panel | Missing,
    draw: Callable[[Panel], figures.Rendered],
    rows: Callable[[Panel], tuple[list[str], list[list[str]]]],
) -> Item:
    if isinstance(panel, Missing):
        return Item(title, missing=panel.reason)
    columns, body = rows(panel)
    return Item(
        title, figure=draw(panel), table=TableData(f"{title}: numbers", columns, body), notes=tuple(panel.notes)
    )


def figure_items(data: SweepData, *, workdir: Path, scenes: int) -> list[Item]:
    """Every figure of the report, drawn or with what is missing."""
    items = []
    for param, title, xlabel, log2 in SWEPT:
        items.append(
            _item(
                title,
                aggregate.proxy_success_vs(data, param),
                lambda p, t=title, x=xlabel, lg=log2: figures.success_vs(
                    p, title=t, xlabel=x, log2_x=lg, caption=CAPTION_PROXY
                ),
                lambda p, n=param: _rate_rows(p.points, x_name=n),
            )
        )
    items.append(
        _item(
            TITLE_SIM,
            aggregate.simulated_evaluation(data),
            lambda p: figures.bars(
                p, title=TITLE_SIM, ylabel="success rate of simulated picks (95% CI)", caption=CAPTION_SIM
            ),
            lambda p: _rate_rows(sorted(p.points, key=lambda e: (e.x, e.series)), x_name="setting", ema=False),
        )
    )
    items.append(_item(paired.TITLE, paired.paired_differences(data), paired.figure, paired.rows))
    items.append(_item(agreement.TITLE, agreement.proxy_agreement(data), agreement.figure, agreement.rows))
    items.append(
        _item(
            TITLE_ENTROPY,
            aggregate.entropy_pairs(data),
            lambda p: figures.bars(
                p,
                title=TITLE_ENTROPY,
                ylabel="entropy of the map at the labelled angle (nats)",
                rates=False,
                caption=CAPTION_ENTROPY,
            ),
            lambda p: _entropy_rows(p.points),
        )
    )
    from dashboards.affordance import TITLE, affordance_figure

    try:
        maps = (
            Missing("not asked for (--scenes 0)")
            if scenes < 1
            else affordance_figure(data, workdir=workdir, scenes=scenes)
        )
    except (MlflowException, OSError, ValueError) as e:  # an artifact that cannot be fetched or read
        maps = Missing(f"could not read the logged affordance maps: {e}")
    items.append(Item(TITLE, missing=maps.reason) if isinstance(maps, Missing) else Item(TITLE, figure=maps))
    return items


def trial_tables(data: SweepData) -> list[TableData]:
    from ablations.progress import format_cell

    out = []
    for t in data.summary.tables:
        columns = ["trial", "status", *t.param_columns, *map(str, t.value_columns)]
        rows = [
            [
                r.name,
                r.status,
                *(format_cell(r.params.get(c)) for c in t.param_columns),
                *(format_cell(r.values.get(c, "")) for c in t.value_columns),
            ]
            for r in t.rows
        ]
        out.append(TableData(f"stage {t.stage} ({data.roles.get(t.stage, '?')})", columns, rows))
    return out


def compute_table(data: SweepData) -> TableData:
    """Minutes the steps of each stage took in their workers (``step_seconds``), a trial reused from
    another sweep counted where it ran: what the sweep costs from scratch on the same machine, before
    trials run side by side. Runs from before the metric existed are counted as untimed."""
    rows, total, timed_all = [], 0.0, 0
    for stage in data.stages:
        trials = [t for t in data.trials if t.stage == stage]
        timed = [float(t.metrics[STEP_SECONDS]) for t in trials if STEP_SECONDS in t.metrics]
        total, timed_all = total + sum(timed), timed_all + len(timed)
        rows.append(
            [
                stage,
                str(len(trials)),
                str(len(timed)),
                f"{sum(timed) / 60:.1f}" if timed else "-",
                f"{sum(timed) / 60 / len(timed):.1f}" if timed else "-",
            ]
        )
    rows.append(["all stages", str(len(data.trials)), str(timed_all), f"{total / 60:.1f}" if timed_all else "-", ""])
    columns = ["stage", "trials", "timed", "step minutes in all", "per timed trial"]
    return TableData("compute by stage (the steps' own time in their workers)", columns, rows)


def sweep_warnings(data: SweepData) -> list[str]:
    if not data.trials:
        return [f"sweep {data.sweep!r} has no trial runs (parent run {data.parent_run_id}): nothing to plot"]
    out = []
    finished = sum(t.finished for t in data.trials)
    if finished == 0:
        out.append(f"none of the {len(data.trials)} trials of sweep {data.sweep!r} finished: nothing to plot")
    elif finished < len(data.trials):
        out.append(
            f"{len(data.trials) - finished} of {len(data.trials)} trials did not finish; their results are missing"
        )
    return out


def build_report(
    *, tracking_uri: str, sweep: str, out_dir: Path, scenes: int = 3, log: bool = True, figures_dir: Path | None = None
) -> ReportOutcome:
    """Write ``out_dir/<sweep>.html`` and (``log``) log it to the sweep's parent run; with ``figures_dir``
    also each drawn figure as ``<sweep>-<title>.png`` there. ``dashboards.collect.UnknownSweep`` if no
    such sweep."""
    data = collect_sweep(tracking_uri=tracking_uri, sweep=sweep)
    with tempfile.TemporaryDirectory(prefix="ablations-report-") as tmp:
        items = figure_items(data, workdir=Path(tmp), scenes=scenes)
    warnings = sweep_warnings(data)
    tags = data.parent_tags
    meta = {
        "parent run": data.parent_run_id,
        "scale": tags.get("ablations.scale", "?"),
        "commit": tags.get("ablations.git_commit", "?"),
        "trials": len(data.trials),
        "tracking": tracking_uri,
    }
    tables = trial_tables(data) + ([compute_table(data)] if data.trials else [])
    html = page(sweep=sweep, meta=meta, warnings=warnings, items=items, tables=tables)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{_safe(sweep)}.html"
    tmp_path = path.with_name(f".{path.name}.tmp")
    tmp_path.write_text(html, encoding="utf-8")
    tmp_path.replace(path)
    figure_files = [] if figures_dir is None else _write_figures(items, Path(figures_dir), prefix=_safe(sweep))
    artifact = None
    if log:
        from mlflow import MlflowClient

        MlflowClient(tracking_uri=tracking_uri).log_artifact(data.parent_run_id, str(path), ARTIFACT_DIR)
        artifact = f"{ARTIFACT_DIR}/{path.name}"
    return ReportOutcome(
        path=path,
        drawn=[i.title for i in items if i.figure is not None],
        missing={i.title: i.missing or "" for i in items if i.figure is None},
        warnings=warnings,
        parent_run_id=data.parent_run_id,
        artifact=artifact,
        figure_files=figure_files,
        verdicts=next((i.table for i in items if i.title == paired.TITLE and i.table is not None), None),
    )


def _write_figures(items: list[Item], folder: Path, *, prefix: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for item in items:
        if item.figure is None:
            continue
        path = folder / f"{prefix}-{_safe(item.title.lower())}.png"
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(item.figure.png)
        tmp.replace(path)  # a figure already there is replaced whole or not at all
        out.append(path)
    return out


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "sweep"
