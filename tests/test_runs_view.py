"""``ablations runs`` people can read (issue 17): tables that fit their console with no number cut, the
student-minus-teacher difference matched through lineage, ``--json``/``--csv`` that round-trip to the
Python API's DataFrame, ``ablations.runs``/``ablations.sweep`` in process, and ``ablations --version``."""

from __future__ import annotations

import io
import json
import re
from importlib.metadata import version
from typing import Any

import ablations
import pandas as pd
import pytest
from ablations.cli import UsageError, main
from ablations.plan import build_plan
from ablations.progress import Summary, SummaryRow, SummaryTable, print_summary
from ablations.spec import load_study
from ablations.tablefit import DELTA, format_value
from rich.console import Console

from tests.toy_lineage import lineage_sweep


def _numbers(rows: list[dict[str, Any]]) -> list[tuple[str, Any]]:
    return [(c, v) for row in rows for c, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _whole(text: str, shown: str) -> bool:
    """Whether ``shown`` stands in ``text`` as a whole number (not the start or end of a longer one)."""
    return re.search(rf"(?<![\d.]){re.escape(shown)}(?![\d.])", text) is not None


def _assert_fits(text: str, rows: list[dict[str, Any]], *, width: int) -> None:
    assert "…" not in text, text
    assert max(len(line) for line in text.splitlines()) <= width, text
    for column, value in _numbers(rows):
        assert _whole(text, format_value(column, value)), (column, value, text)


def test_wide_tables_fit_any_console_in_blocks() -> None:
    long_names = [
        "teacher_angle_proxy_success_rate_ema",
        "teacher_angle_proxy_success_rate",
        "paired/a vs b/diff",
        "proxy_success_rate_ema",
        "entropy",
        "top5_rate",
        "val_loss",
        "n_train",
        f"{DELTA}entropy",
    ]
    rows = tuple(
        SummaryRow(
            name=f"student[label_fraction={f},angles_sampled=16,top_n=1,seed=0]",
            status="finished",
            run_id=f"{i:032x}",
            params={"label_fraction": f},
            values={c: (123456 if c == "n_train" else 0.7254321 * (i + 1) - 0.3) for c in long_names},
        )
        for i, f in enumerate((0.25, 0.5, 1.0))
    )
    table = SummaryTable(stage="student", param_columns=("label_fraction",), value_columns=tuple(long_names), rows=rows)
    cells = [{**r.params, **r.values} for r in rows]
    for width in (60, 80, 100, 160):
        console = Console(file=io.StringIO(), width=width, record=True)
        print_summary(console, Summary(tables=(table,), replay_run_id=None))
        _assert_fits(console.export_text(), cells, width=width)


@pytest.fixture(scope="module")
def lineage(mlflow_server: str, ray_session: None) -> Any:
    study_file, runs, outcome = lineage_sweep(mlflow_server)
    assert outcome.exit_code == 0, [r.error for r in outcome.records]
    return study_file, runs, outcome


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    capsys.readouterr()
    assert main(list(argv)) == 0
    return capsys.readouterr().out


def test_json_round_trips_to_the_api_frame(
    lineage: Any, mlflow_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    study_file, _, outcome = lineage
    name = load_study(study_file).name
    rows = json.loads(_cli(capsys, "runs", name, "--json", "--tracking-uri", mlflow_server))
    frame = ablations.runs(name, tracking_uri=mlflow_server)
    pd.testing.assert_frame_equal(pd.DataFrame(rows), frame)
    assert list(frame.columns[:4]) == ["stage", "trial", "status", "run_id"]
    assert sorted(frame.stage) == ["student"] * 4 + ["teacher"] * 2
    assert set(frame.run_id) == {r.run_id for r in outcome.records if r.stage in ("teacher", "student")}

    csv = pd.read_csv(io.StringIO(_cli(capsys, "runs", name, "--csv", "--tracking-uri", mlflow_server)))
    assert list(csv.columns) == list(frame.columns) and len(csv) == len(frame)
    pd.testing.assert_series_equal(csv["score"], frame["score"])


def test_students_show_their_own_teachers_difference(lineage: Any, mlflow_server: str) -> None:
    study_file, _, outcome = lineage
    plan = build_plan(load_study(study_file))
    results = {r.key: r.result for r in outcome.records}
    frame = ablations.runs(plan.study.name, tracking_uri=mlflow_server).set_index("trial")
    for student in plan.of_stage("student"):
        mine, theirs = results[student.key], results[student.lineage["teacher"]]  # the plan's own lineage
        assert frame.loc[student.name, f"{DELTA}score"] == pytest.approx(mine["score"] - theirs["score"])
        assert frame.loc[student.name, f"{DELTA}entropy"] == pytest.approx(mine["entropy"] - theirs["entropy"])
    assert f"{DELTA}agreement" not in frame.columns  # the teachers have no agreement to subtract
    assert f"{DELTA}n_train" not in frame.columns  # a count, not a measure: no difference
    assert frame.loc[frame.stage == "teacher", f"{DELTA}score"].isna().all()


@pytest.mark.parametrize("columns", [80, 100])
def test_no_number_is_cut_at_the_terminals_width(
    lineage: Any, mlflow_server: str, columns: int, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    study_file, _, _ = lineage
    name = load_study(study_file).name
    rows = json.loads(_cli(capsys, "runs", name, "--json", "--tracking-uri", mlflow_server))
    monkeypatch.setenv("COLUMNS", str(columns))  # what a terminal of that width tells rich, or a pipe asks for
    text = _cli(capsys, "runs", name, "--tracking-uri", mlflow_server)
    _assert_fits(text, [{k: v for k, v in row.items() if k != "run_id"} for row in rows], width=columns)
    assert f"{DELTA}" in text and "minus its own teacher" in text


def test_sweep_api_resumes_in_process(lineage: Any, mlflow_server: str) -> None:
    study_file, runs, first = lineage
    again = ablations.sweep(
        study_file, tracking_uri=mlflow_server, runs_dir=runs, console=Console(file=io.StringIO()), report=False
    )
    assert again.exit_code == 0 and again.ran == 0 and again.reused == len(first.records)
    assert again.parent_run_id == first.parent_run_id
    with pytest.raises(UsageError, match="no sweep named"):
        ablations.runs("no-such-sweep-at-all", tracking_uri=mlflow_server)


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert version("grasping-student") in _cli(capsys, "--version")
    assert ablations.__version__ == version("grasping-student")


def test_a_result_table_that_is_not_a_mapping_is_refused_naming_the_trial() -> None:
    from ablations.progress import build_summary
    from ablations.stepresult import ResultError
    from ablations.track import FINISHED, TrialRecord

    good = TrialRecord(
        key="a",
        stage="s",
        name="s[seed=0]",
        labels={"seed": 0},
        status=FINISHED,
        result={"role": "teacher", "loss": 0.5, "table": {"score": 1.0, "_hidden": 2}},
    )
    bad = TrialRecord(
        key="b", stage="s", name="s[seed=1]", labels={"seed": 1}, status=FINISHED, result={"loss": 0.5, "table": [1, 2]}
    )
    (table,) = build_summary(["s"], [good]).tables
    assert table.value_columns == ("score",)  # the table's own columns; no role, nothing hidden
    with pytest.raises(
        ResultError, match=r"trial s\[seed=1\]: result key 'table' is list \[1, 2\]; it must be a mapping"
    ):
        build_summary(["s"], [good, bad])
