"""The terminal side of a sweep: a live progress display while it runs, and the summary tables after.

The summary is built as plain data (``Summary``) first and rendered second, so tests and
``ablations runs`` compare values, and the terminal gets the same tables either way. A trial's columns
are what its result says the table shows (``ablations.stepresult``: its ``table``, else its scalars).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ablations.stepresult import table_values
from ablations.track import FAILED, FINISHED, REUSED, RUNNING, SKIPPED, TrialRecord
from ablations.trialprogress import TrialProgress

_DONE = (FINISHED, REUSED, FAILED, SKIPPED)


@dataclass(frozen=True)
class SummaryRow:
    """One trial in a summary table."""

    name: str
    status: str
    run_id: str | None
    params: Mapping[str, Any]
    values: Mapping[str, Any]


@dataclass(frozen=True)
class SummaryTable:
    """The trials of one summary stage: varying params, then scalar results."""

    stage: str
    param_columns: tuple[str, ...]
    value_columns: tuple[str, ...]
    rows: tuple[SummaryRow, ...]


@dataclass(frozen=True)
class Summary:
    """What a sweep reports at the end."""

    tables: tuple[SummaryTable, ...]
    replay_run_id: str | None
    """A trial that logged episodes, for the ``ablations replay`` hint."""

    def table(self, stage: str) -> SummaryTable:
        return next(t for t in self.tables if t.stage == stage)


def format_cell(value: Any) -> str:
    """Numbers to 4 significant digits (integers whole), strings as they are."""
    if isinstance(value, bool) or isinstance(value, str):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value) or math.isinf(value):
            return str(value)
        return f"{value:.4g}"
    return "" if value is None else str(value)


def build_summary(stages: Sequence[str], records: Iterable[TrialRecord]) -> Summary:
    records = list(records)
    tables = []
    for stage in stages:
        rows_of = [r for r in records if r.stage == stage]
        label_keys: list[str] = []
        for r in rows_of:
            label_keys += [k for k in r.labels if k not in label_keys]
        varying = tuple(k for k in label_keys if len({repr(r.labels.get(k)) for r in rows_of}) > 1)
        value_keys: list[str] = []
        rows = []
        for r in rows_of:
            values = table_values(r.result, trial=f"trial {r.name}")
            value_keys += [k for k in values if k not in value_keys]
            rows.append(
                SummaryRow(
                    name=r.name,
                    # A reused trial is a finished one: the table is the same however it was obtained.
                    status=FINISHED if r.status == REUSED else r.status,
                    run_id=r.run_id,
                    params={k: r.labels.get(k) for k in varying},
                    values=values,
                )
            )
        # A result entry that only repeats a varying param (same value in every row) is not shown twice.
        shown = tuple(
            k for k in value_keys if k not in varying or any(row.values.get(k) != row.params.get(k) for row in rows)
        )
        tables.append(SummaryTable(stage, varying, shown, tuple(rows)))
    replay = next((r.run_id for r in records if r.episodes > 0 and r.status in (FINISHED, REUSED)), None)
    return Summary(tables=tuple(tables), replay_run_id=replay)


def print_summary(console: Console, summary: Summary) -> None:
    """Every table, split into blocks of columns that fit the console (``ablations.tablefit``)."""
    from ablations.tablefit import fitted_tables  # it builds on this module's tables

    for table in summary.tables:
        for block in fitted_tables(table, width=console.width):
            console.print(block)


class SweepProgress:
    """A live display of a running sweep: overall bar, a line per stage, and the running trials."""

    def __init__(self, records: Sequence[TrialRecord], *, stages: Sequence[str], console: Console) -> None:
        self.records = {r.key: r for r in records}
        self.stages = list(stages)
        self.console = console
        self._started: dict[str, float] = {}
        self._progress: dict[str, TrialProgress] = {}
        """Running trials' last reported progress (``trial_progress``), by key."""
        self._bar = Progress(
            TextColumn("[bold]trials"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        )
        self._task = self._bar.add_task("trials", total=len(records))
        self._live = Live(self._render(), console=console, refresh_per_second=4, transient=False)

    def __enter__(self) -> SweepProgress:
        self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.refresh()
        self._live.__exit__(*exc)
        if not self.console.is_terminal:
            self.console.print()  # the last non-interactive render ends without a newline

    def _render(self) -> Group:
        table = Table(box=None, padding=(0, 2), show_edge=False)
        for col in ("stage", "done", "running", "failed", "skipped"):
            table.add_column(col, justify="left" if col == "stage" else "right")
        for stage in self.stages:
            rs = [r for r in self.records.values() if r.stage == stage]
            n = {s: sum(r.status == s for r in rs) for s in (FINISHED, REUSED, RUNNING, FAILED, SKIPPED)}
            done = n[FINISHED] + n[REUSED]
            table.add_row(stage, f"{done}/{len(rs)}", str(n[RUNNING]), str(n[FAILED]), str(n[SKIPPED]))
        running = [r for r in self.records.values() if r.status == RUNNING]
        lines = "\n".join(f"  [cyan]▶[/] {escape(self.running_line(r.key))}" for r in running[:12])
        if len(running) > 12:
            lines += f"\n  … and {len(running) - 12} more"
        return Group(self._bar, table, lines) if lines else Group(self._bar, table)

    def running_line(self, key: str, *, now_ms: int | None = None) -> str:
        """A running trial's line: its name, then ``epoch 3/8 · ETA 2m10s`` once its step reported any."""
        progress = self._progress.get(key)
        name = self.records[key].name
        return name if progress is None else f"{name}  {progress.describe(now_ms or int(time.time() * 1000))}"

    def trial_progress(self, progress: Mapping[str, TrialProgress]) -> None:
        """The running trials' latest progress by key (the driver reads it from their runs)."""
        self._progress.update(progress)
        self.refresh()

    def refresh(self) -> None:
        done = sum(r.status in _DONE for r in self.records.values())
        self._bar.update(self._task, completed=done)
        self._live.update(self._render())

    def note(self, text: str) -> None:
        self._live.console.print(text)

    def started(self, key: str) -> None:
        self._started[key] = time.monotonic()
        self.records[key].status = RUNNING
        self.refresh()

    def ended(self, key: str) -> None:
        rec = self.records[key]
        self._progress.pop(key, None)
        if key in self._started:
            rec.duration_s = time.monotonic() - self._started[key]
        took = f" in {rec.duration_s:.1f} s" if rec.duration_s is not None else ""
        if rec.step_s is not None and rec.duration_s is not None and rec.duration_s - rec.step_s >= 1:
            # Ray queues a launched trial until a CPU frees up: say how much of the time was that wait.
            took = f" in {rec.step_s:.1f} s (after {rec.duration_s - rec.step_s:.0f} s waiting for resources)"
        name = escape(rec.name)
        if rec.status == FINISHED:
            self.note(f"[green]✓[/] {name} finished{took}")
        elif rec.status == FAILED:
            self.note(f"[red]✗[/] {name} failed{took}: {escape(rec.error or '')} (run {rec.run_id})")
        elif rec.status == SKIPPED:
            self.note(f"[yellow]-[/] {name} skipped: {escape(rec.skipped_because or '')} failed")
        self.refresh()
