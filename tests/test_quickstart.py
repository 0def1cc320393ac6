"""The quickstart study end to end at smoke scale: the CLI, a real local Ray, a real `mlflow server`,
real pybullet picks and real .rrd recordings; then the same command again reuses every trial."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from ablations.cli import main
from ablations.progress import Summary
from ablations.spec import load_study
from ablations.sweep import run_sweep
from mlflow.tracking import MlflowClient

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
    assert stages == sorted(
        [
            "data",
            "proxy",
            "teacher",
            "teacher",
            "pseudo_labels",
            "pseudo_labels",
            "student",
            "student",
            "maps",
            "maps",
            "evaluate",
            "evaluate",
            "bank",
            "paired",
            "paired",
        ]
    )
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


def test_two_evaluation_modes_episodes_and_paired_bank_states(first_run, mlflow_server, tmp_path):
    """The quickstart judges each pair twice: the paper's episodes, and paired picks on one bank."""
    import pyarrow.parquet as pq

    outcome, _ = first_run
    client = MlflowClient(mlflow_server)
    bank = next(r for r in outcome.records if r.stage == "bank")
    assert bank.result["n_states"] == 60 and bank.result["full_bins"] >= 1
    for rec in (r for r in outcome.records if r.stage == "paired"):
        pair = rec.result["paired"]["student vs teacher"]
        assert pair["n"] == 60
        assert pair["both"] + pair["only_first"] + pair["only_second"] + pair["neither"] == 60
        assert pair["ci_low"] <= pair["diff"] <= pair["ci_high"] and 0 < pair["mcnemar_p"] <= 1
        metrics = client.get_run(rec.run_id).data.metrics
        assert metrics["paired/student vs teacher/diff"] == pytest.approx(pair["diff"])
        assert metrics["pool_workers"] == 2  # resources.actors: auto -> both CPUs of this Ray
        table = pq.read_table(_download(client, rec.run_id, "outcomes.parquet", tmp_path / rec.run_id)).to_pandas()
        assert len(table) == 120 and set(table.model) == {"teacher", "student"}
        by_state = table.pivot(index="unit", columns="model", values="success")
        assert list(by_state.index) == list(range(60))  # every model on every state, paired by state
        assert (by_state.student & ~by_state.teacher).sum() == pair["only_first"]
    for rec in (r for r in outcome.records if r.stage == "evaluate"):
        table = pq.read_table(_download(client, rec.run_id, "outcomes.parquet", tmp_path / rec.run_id)).to_pandas()
        assert (table.groupby("model").size() == 40).all()
        for _, picks in table.groupby("model"):  # each model's picks: episodes 0, 1, 2, ... in order
            assert sorted(set(picks.unit)) == list(range(picks.unit.max() + 1))
            assert list(picks.unit) == sorted(picks.unit)
        assert (
            rec.result["teacher_boot_ci"][0] <= rec.result["teacher_success_rate"] <= rec.result["teacher_boot_ci"][1]
        )


def test_episodes_are_valid_rrd_files_and_replay_fetches_them(first_run, capsys):
    outcome, runs = first_run
    run_id = outcome.summary.replay_run_id
    assert run_id
    assert main(["replay", run_id, "--runs-dir", str(runs), "--print-path"]) == 0
    path = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert path.suffix == ".rrd" and path.stat().st_size > 0
    subprocess.run([str(RERUN), "rrd", "verify", str(path)], check=True, capture_output=True)


def test_training_runs_logged_each_epoch_as_it_ended_with_progress_and_system_metrics(first_run, mlflow_server):
    """Issue 17: live curves (each epoch sent when it ends, the loss every few steps), the progress the
    sweep showed, and MLflow's system metrics on every training trial, at smoke scale."""
    from ablations.trialprogress import PROGRESS_TAG, TrialProgress

    outcome, _ = first_run
    client = MlflowClient(mlflow_server)
    trainers = [r for r in outcome.records if r.stage in ("proxy", "teacher", "student")]
    assert len(trainers) == 5
    for rec in trainers:
        run = client.get_run(rec.run_id)
        assert any(k.startswith("system/cpu_utilization") for k in run.data.metrics), sorted(run.data.metrics)
        assert any(k.startswith("system/system_memory") for k in run.data.metrics)
        epochs = client.get_metric_history(rec.run_id, "train_loss")
        assert [m.step for m in epochs] == list(range(len(epochs)))  # every epoch once, at its index
        # one request per epoch as it ended, not the whole history at the end
        stamps = [m.timestamp for m in epochs]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        progress = TrialProgress.from_tag(run.data.tags[PROGRESS_TAG])
        assert progress is not None and progress.unit == "epoch" and progress.done == progress.total == len(epochs)
    steps = [m.step for r in trainers for m in client.get_metric_history(r.run_id, "step_loss")]
    assert steps and all(s % 10 == 0 for s in steps)  # the loss every 10 optimizer steps, at the global step
    for rec in (r for r in outcome.records if r.stage in ("evaluate", "paired")):
        picks = TrialProgress.from_tag(client.get_run(rec.run_id).data.tags[PROGRESS_TAG])
        assert picks is not None and picks.unit == "picks" and picks.done == picks.total > 0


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
    assert "reused 15 finished trials" in out and "evaluate" in out and "ablations replay" in out


def _download(client: MlflowClient, run_id: str, path: str, dest: Path) -> Path:
    return Path(client.download_artifacts(run_id, path, str(dest)))


def test_ray_data_pseudo_labels_equal_inline_labelling(first_run, mlflow_server, tmp_path):
    """The quickstart labels its scenes through Ray Data; the same teacher, inline, gives the same labels."""
    import json

    import numpy as np

    from grasping import step_data, studies
    from grasping.data import read_dataset
    from tests.inline_ctx import InlineContext, InlineUpstream

    outcome, _ = first_run
    client = MlflowClient(mlflow_server)
    rec = next(r for r in outcome.records if r.stage == "pseudo_labels")
    run = client.get_run(rec.run_id)
    assert run.data.params["engine"] == "ray_data"
    keys = json.loads(run.data.tags["ablations.upstream_runs"])
    assert set(keys) >= {"data", "teacher"}, keys
    up = {}
    for stage in ("data", "teacher"):
        root = tmp_path / stage
        root.mkdir()
        up_run = client.get_run(keys[stage])
        for path in ("dataset", "splits.json", "model"):
            if any(a.path == path for a in client.list_artifacts(up_run.info.run_id)):
                _download(client, up_run.info.run_id, path, root)
        up[stage] = InlineUpstream(stage=stage, params={}, result={}, artifact_root=root)
    ctx = InlineContext(tmp_path / "inline", upstreams=up)
    assert studies.pseudo_label(ctx, angles_sampled=16, top_n=1, engine="inline")["engine"] == "inline"
    mine = read_dataset(ctx.artifact_root / "labels")
    theirs = read_dataset(_download(client, rec.run_id, "labels", tmp_path / "ray"))
    assert len(mine) == len(theirs) > 0
    assert list(mine.scene_id) == list(theirs.scene_id)
    assert (mine.row == theirs.row).all() and (mine.col == theirs.col).all()
    assert (mine.angle_index == theirs.angle_index).all()
    np.testing.assert_allclose(
        np.load(ctx.artifact_root / step_data.LABEL_SCORES),
        np.load(_download(client, rec.run_id, step_data.LABEL_SCORES, tmp_path / "scores")),
        rtol=1e-5,
    )


def test_report_of_the_quickstart_renders_in_chromium(first_run, mlflow_server, tmp_path):
    """`ablations report` on the real sweep: every figure it drew loads in a real headless browser."""
    from dashboards.browser import check_page
    from dashboards.report import build_report

    out = build_report(tracking_uri=mlflow_server, sweep="quickstart", out_dir=tmp_path)
    shown = check_page(out.path)
    assert len(out.drawn) >= 3, out
    assert "Affordance maps: teacher vs student on the same scenes" in out.drawn, out.missing  # the maps stage's
    assert shown.loaded == shown.total == len(out.drawn) and not shown.failed
