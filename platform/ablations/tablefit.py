"""Summary tables laid out for the width they are given, with no number cut.

A table too wide for its console is split into blocks of columns, each block repeating the trial
column (as pandas prints a wide frame), instead of letting rich squeeze every column to ``0.4…``. A
long header wraps at its ``_``, ``.``, ``/`` and spaces (``teacher_angle_`` / ``proxy_success_`` /
``rate_ema``) so that a column is as wide as its numbers rather than its name; a long trial name wraps
after its commas. Cells are formatted here (4 significant digits; a difference with its sign), so
what a reader sees is what ``ablations runs --json`` holds, rounded. Should a single column still not
fit (a console a few characters wide), it folds onto more lines: never an ellipsis.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

from rich.markup import escape
from rich.table import Table

from ablations.progress import SummaryTable, format_cell
from ablations.track import FAILED, SKIPPED

DELTA = "Δ "
"""Prefix of a difference column (``Δ score``: a student's score minus its own teacher's)."""
_BREAKS = re.compile(r"[^_./ ]+[_./ ]*|[_./ ]+")
_NAME_BREAKS = re.compile(r"[^,]+,?")
_CELL_OVERHEAD = 3  # rich's box: one space of padding each side and one rule per column
HEADER_LINES = 3
"""A header wraps into about this many lines before its column widens for it."""


def format_value(column: str, value: object) -> str:
    """A cell: ``format_cell``, and an explicit sign on differences (``+0.02``)."""
    text = format_cell(value)
    if column.startswith(DELTA) and isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return f"+{text}"
    return text


def _pack(pieces: Sequence[str], width: int) -> list[str]:
    """Greedy lines of at most ``width`` characters (a piece longer than that gets a line of its own)."""
    lines: list[str] = []
    line = ""
    for piece in pieces:
        if line and len(line + piece.rstrip()) > width:
            lines.append(line.rstrip())
            line = piece
        else:
            line += piece
    lines.append(line.rstrip())
    return lines


def wrap_header(header: str, *, cells_width: int) -> list[str]:
    """``header`` in lines about as wide as its cells (at most ``HEADER_LINES`` of them where a break allows)."""
    pieces = _BREAKS.findall(header) or [header]
    longest = max(len(p.rstrip()) for p in pieces)
    width = max(cells_width, longest, min(len(header), math.ceil(len(header) / HEADER_LINES)))
    return _pack(pieces, width)


@dataclass(frozen=True)
class _Column:
    header: list[str]
    cells: list[str]
    justify: str

    @property
    def width(self) -> int:
        return max(len(line) for text in [*self.header, *self.cells] for line in text.split("\n"))


def _value_column(name: str, cells: list[str], *, justify: str = "right") -> _Column:
    widest = max((len(c) for c in cells), default=0)
    return _Column(header=wrap_header(name, cells_width=widest), cells=cells, justify=justify)


def _trial_column(names: list[str], *, limit: int) -> _Column:
    """Trial names, wrapped after their commas where one is wider than ``limit``."""
    cells = [name if len(name) <= limit else "\n".join(_pack(_NAME_BREAKS.findall(name), limit)) for name in names]
    return _Column(header=["trial"], cells=cells, justify="left")


def _blocks(columns: list[_Column], *, room: int) -> list[list[_Column]]:
    """The columns in order, as few per block as fit in ``room`` characters (at least one a block)."""
    blocks: list[list[_Column]] = [[]]
    used = 0
    for column in columns:
        need = column.width + _CELL_OVERHEAD
        if blocks[-1] and used + need > room:
            blocks.append([])
            used = 0
        blocks[-1].append(column)
        used += need
    return blocks


def fitted_tables(table: SummaryTable, *, width: int) -> list[Table]:
    """``table`` as rich tables of at most ``width`` characters each: the trial column, then as many of
    the params, results and status as fit, block after block."""
    names = [row.name for row in table.rows]
    trial = _trial_column(names, limit=max(16, width // 3))
    columns = [
        _value_column(c, [format_value(c, row.params.get(c)) for row in table.rows]) for c in table.param_columns
    ]
    columns += [
        _value_column(c, [format_value(c, row.values[c]) if c in row.values else "" for row in table.rows])
        for c in table.value_columns
    ]
    status = _value_column("status", [row.status for row in table.rows], justify="left")
    columns.append(status)
    blocks = _blocks(columns, room=width - 1 - (trial.width + _CELL_OVERHEAD))
    out = []
    for i, block in enumerate(blocks):
        title = table.stage if len(blocks) == 1 else f"{table.stage} ({i + 1}/{len(blocks)})"
        rendered = Table(title=f"[bold]{escape(title)}[/]", title_justify="left")
        for column in [trial, *block]:
            style = "cyan" if column is trial else ("green" if column.justify == "right" else None)
            rendered.add_column(
                escape("\n".join(column.header)),
                justify=column.justify,  # type: ignore[arg-type]
                width=column.width,
                overflow="fold",
                style=style,
            )
        for r, row in enumerate(table.rows):
            cells = [escape(column.cells[r]) for column in [trial, *block]]
            if block[-1] is status and row.status in (FAILED, SKIPPED):
                colour = "red" if row.status == FAILED else "yellow"
                cells[-1] = f"[{colour}]{cells[-1]}[/]"
            rendered.add_row(*cells)
        out.append(rendered)
    return out
