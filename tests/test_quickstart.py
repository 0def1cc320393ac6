"""The quickstart study end to end at smoke scale: the CLI, a real local Ray, a real `mlflow server`,
real pybullet picks and real .rrd recordings; then the same command again reuses every trial."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from mlflow.tracking import MlflowClient

from ablations.cli import main
from ablations.progress import Summary
from ablations.spec import load_study
from ablations.sweep import run_sweep

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "experiments" / "quickstart.yaml"
RERUN = Path(sys.executable).with_name("rerun")


def _values(summary: Summary) -> dict[str, list]:
    return {t.stage: [(r.name, dict(r.values)) for r in t.rows] for t in summary.tables}


@pytest.fixture(scope="module")
def first_run(mlflow_server, ray_session, tmp_path_factory):
    runs = tmp_path_factory.mktemp("quickstart-runs")
    outcome = run_sweep(load_study(STUDY), tracking_uri=mlflow_server, runs_root=runs, scale="smoke")
    return outcome, runs


def test_quickstart_runs_every_stage_and_tracks_it(first_run, mlflow_server):
    outcome, _ = first_run
    assert outcome.exit_code == 0, [r.error for r in outcome.failed]
    client = MlflowClient(mlflow_server)
    parent = client.get_run(outcome.parent_run_id)
    assert parent.info.status == "FINISHED"
    children = mlflow.search_runs(
        experiment_ids=[outcome.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{outcome.parent_run_id}'",
        output_format="list",
    )
    stages = sorted(run.data.tags["ablations.stage"] for run in children)
    assert stages == sorted(["data", "proxy", "teacher", "teacher", "pseudo_labels", "pseudo_labels",
                             "student", "student", "evaluate", "evaluate"])
    assert {run.info.status for run in children} == {"FINISHED"}
    for run in children:
        assert run.data.tags.get("ablations.git_commit"), "every trial is tagged with the commit"
        assert "ablations.trial_key" in run.data.tags
    teachers = [r for r in children if r.data.tags["ablations.stage"] == "teacher"]
    assert sorted(float(r.data.params["label_fraction"]) for r in teachers) == [0.25, 1.0]
    assert all("proxy_success_rate" in r.data.metrics for r in teachers)
    evaluate = outcome.summary.table("evaluate")
    for row in evaluate.rows:
        assert 0.0 <= row.values["teacher_success"] <= 1.0 and row.values["teacher_picks"] == 40
        assert 0.0 <= row.values["student_success"] <= 1.0 and row.values["student_picks"] == 40


def test_episodes_are_valid_rrd_files_and_replay_fetches_them(first_run, capsys):
    outcome, runs = first_run
    run_id = outcome.summary.replay_run_id
    assert run_id
    assert main(["replay", run_id, "--runs-dir", str(runs), "--print-path"]) == 0
    path = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert path.suffix == ".rrd" and path.stat().st_size > 0
    subprocess.run([str(RERUN), "rrd", "verify", str(path)], check=True, capture_output=True)


def test_second_run_reuses_every_trial_and_prints_the_same_table(first_run, mlflow_server, capsys):
    outcome, runs = first_run
    again = run_sweep(load_study(STUDY), tracking_uri=mlflow_server, runs_root=runs, scale="smoke")
    assert again.exit_code == 0
    assert again.ran == 0 and again.reused == len(outcome.records)
    assert again.parent_run_id == outcome.parent_run_id
    assert _values(again.summary) == _values(outcome.summary)
    # through the CLI too: it says so and prints the table
    assert main(["sweep", str(STUDY), "--runs-dir", str(runs), "--scale", "smoke"]) == 0
    out = capsys.readouterr().out
    assert "reused 10 finished trials" in out and "evaluate" in out and "ablations replay" in out
