"""``ablations runs``: a sweep's comparison table read back from MLflow, as text, JSON, CSV or a DataFrame.

The rows are the trials of the study's summary stages, the columns those of ``ablations.progress``
(varying grid values, then scalar results), plus, where a study has both, the difference of a student
and its own teacher: a stage whose results all declare ``role: student`` gets ``Δ METRIC`` beside every
real-valued metric (not a count such as ``n_train``) it shares with the nearest ancestor trial whose
stage's results declare ``role: teacher``, matched through the runs' upstream tags (lineage), never by
name. The roles are the results' own words: the platform knows no science.

The machine-readable forms hold the same rows and columns as the text: one object (or CSV line) per
trial with ``stage``, ``trial``, ``status`` and ``run_id`` first, null where a stage has no such column.
Values are the results' own (full precision; a NaN is null); the text rounds them to 4 digits.

The sweep is read by ``ablations.readback``, the reader the report uses too.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from ablations.progress import Summary, SummaryRow, SummaryTable, build_summary
from ablations.readback import read_sweep
from ablations.stepresult import declared_role, table_values
from ablations.tablefit import DELTA
from ablations.track import Tracker, TrialRecord

if TYPE_CHECKING:
    import pandas as pd

ID_COLUMNS = ("stage", "trial", "status", "run_id")
STUDENT, TEACHER = "student", "teacher"
"""The roles (a result's ``role`` entry) whose difference the table shows."""


@dataclass(frozen=True)
class RunsView:
    """A sweep as ``ablations runs`` shows it."""

    sweep: str
    parent_run_id: str
    summary: Summary
    """The summary tables, difference columns included."""

    @property
    def columns(self) -> list[str]:
        """Every column of the rows, in the order of the tables."""
        names = list(ID_COLUMNS)
        for table in self.summary.tables:
            names += [c for c in (*table.param_columns, *table.value_columns) if c not in names]
        return names

    def rows(self) -> list[dict[str, Any]]:
        """One mapping per trial with every column (None where its stage has no such column)."""
        out = []
        for table in self.summary.tables:
            for row in table.rows:
                cells = {
                    "stage": table.stage,
                    "trial": row.name,
                    "status": row.status,
                    "run_id": row.run_id,
                    **{c: row.params.get(c) for c in table.param_columns},
                    **row.values,
                }
                out.append({c: _plain(cells.get(c)) for c in self.columns})
        return out

    def frame(self) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(self.rows(), columns=self.columns)

    def to_json(self) -> str:
        return json.dumps(self.rows(), indent=1, ensure_ascii=False)

    def to_csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, lineterminator="\n")
        writer.writeheader()
        for row in self.rows():
            # Lists and mappings (a grid over lists) as JSON; None as an empty cell.
            writer.writerow({k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in row.items()})
        return buffer.getvalue()


def _plain(value: Any) -> Any:
    """A value as JSON holds it: NaN and infinities (which JSON has not) become None."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _role(records: Sequence[TrialRecord]) -> str | None:
    """The role every finished trial of a stage declares, if they agree."""
    roles = [declared_role(r.result) for r in records if r.result is not None]
    return roles[0] if roles and all(role == roles[0] for role in roles) else None


def _teachers(records: Sequence[TrialRecord]) -> dict[str, TrialRecord]:
    """Student trial key -> its own teacher: the nearest ancestor, by upstream tags, of a teacher stage."""
    by_key = {r.key: r for r in records}
    roles = {s: _role([r for r in records if r.stage == s]) for s in {r.stage for r in records}}
    upstream = {r.key: r.upstream.values() for r in records if r.run_id}
    found: dict[str, TrialRecord] = {}
    for student in (r for r in records if roles[r.stage] == STUDENT):
        pending, seen = deque(upstream.get(student.key, ())), set()
        while pending:
            key = pending.popleft()
            if key in seen or key not in by_key:
                continue
            seen.add(key)
            if roles[by_key[key].stage] == TEACHER:
                found[student.key] = by_key[key]
                break
            pending.extend(upstream.get(key, ()))
    return found


def _measure(value: Any) -> bool:
    """A value whose difference means something: a finite float (a rate, a loss); an int is a count (a
    training set's size, an epoch), and a teacher and student's counts are not compared."""
    return isinstance(value, float) and math.isfinite(value)


def with_differences(summary: Summary, records: Sequence[TrialRecord]) -> Summary:
    """``summary`` with a ``Δ METRIC`` column after each real-valued metric a student shares with its teacher."""
    teachers = _teachers(records)
    by_run = {r.run_id: r for r in records if r.run_id}
    tables = []
    for table in summary.tables:
        rows, columns = [], list(table.value_columns)
        for row in table.rows:
            teacher = teachers.get(by_run[row.run_id].key) if row.run_id in by_run else None
            theirs = table_values(teacher.result, trial=f"trial {teacher.name}") if teacher else {}
            deltas = {
                f"{DELTA}{c}": row.values[c] - theirs[c]
                for c in table.value_columns
                if _measure(row.values.get(c)) and _measure(theirs.get(c))
            }
            rows.append(replace(row, values={**row.values, **deltas}))
            for c in table.value_columns:
                name = f"{DELTA}{c}"
                if name in deltas and name not in columns:
                    columns.insert(columns.index(c) + 1, name)
        tables.append(replace(table, value_columns=tuple(columns), rows=tuple(rows)))
    return replace(summary, tables=tuple(_distinct(t) for t in tables))


def _distinct(table: SummaryTable) -> SummaryTable:
    """Rename a result column that shares its name with an id or param column (``result.NAME``), so that
    every column of the rows means one thing."""
    taken = set(ID_COLUMNS) | set(table.param_columns)
    rename = {c: f"result.{c}" for c in table.value_columns if c in taken}
    params = {c: f"param.{c}" for c in table.param_columns if c in ID_COLUMNS}
    if not rename and not params:
        return table
    rows = tuple(
        SummaryRow(
            name=r.name,
            status=r.status,
            run_id=r.run_id,
            params={params.get(k, k): v for k, v in r.params.items()},
            values={rename.get(k, k): v for k, v in r.values.items()},
        )
        for r in table.rows
    )
    return SummaryTable(
        stage=table.stage,
        rows=rows,
        param_columns=tuple(params.get(c, c) for c in table.param_columns),
        value_columns=tuple(rename.get(c, c) for c in table.value_columns),
    )


def read_view(tracking_uri: str, sweep: str) -> RunsView | None:
    """The ``ablations runs`` view of ``sweep`` on the server, or None if it has no parent run there."""
    found = read_sweep(Tracker(tracking_uri), sweep)
    if found is None:
        return None
    summary = with_differences(build_summary(found.summary_stages, found.records), found.records)
    return RunsView(sweep=sweep, parent_run_id=found.parent.info.run_id, summary=summary)
