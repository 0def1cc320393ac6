"""Toy sweeps through the real Ray and the real MLflow server: tracking, reuse, failures, --force."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest
from ablations.cli import compare, main
from ablations.readback import read_sweep
from ablations.spec import load_study
from ablations.sweep import SweepOutcome, run_sweep
from ablations.track import FINISHED, REUSED, Tracker
from mlflow import MlflowClient
from rich.console import Console

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")

MAIN = """\
name: {name}
description: toy main sweep
stages:
  data:
    step: tests.toy_steps:make_data
    params: {{n: 5, salt: {salt}}}
  train:
    step: tests.toy_steps:train
    needs: [data]
    params: {{salt: {salt}}}
    grid: {{lr: [0.1, 0.5]}}
    max_concurrent: 1
  distill:
    step: tests.toy_steps:distill
    needs: [train]
    params: {{salt: {salt}}}
  evaluate:
    step: tests.toy_steps:evaluate
    needs: [train, distill]
    params: {{episodes: 2, salt: {salt}}}
summary: [evaluate, train]
"""


def children(client: MlflowClient, parent_id: str) -> list:
    exp = client.get_run(parent_id).info.experiment_id
    return client.search_runs([exp], filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'", max_results=1000)


@pytest.fixture(scope="module")
def main_sweep(tmp_path_factory: pytest.TempPathFactory, mlflow_server: str) -> tuple[Path, Path, SweepOutcome]:
    root = tmp_path_factory.mktemp("main-sweep")
    salt = uuid.uuid4().hex[:8]
    study_file = root / "main.yaml"
    study_file.write_text(MAIN.format(name=f"toy-main-{salt}", salt=salt))
    runs = root / "runs"
    outcome = run_sweep(load_study(study_file), tracking_uri=mlflow_server, runs_root=runs, console=Console(width=160))
    return study_file, runs, outcome


def test_first_run_tracks_parent_children_params_metrics_artifacts(main_sweep, mlflow_server: str) -> None:
    study_file, runs, outcome = main_sweep
    assert outcome.exit_code == 0 and outcome.ran == 7 and outcome.reused == 0
    client = MlflowClient(mlflow_server)
    parent = client.get_run(outcome.parent_run_id)
    name = load_study(study_file).name
    assert parent.info.status == "FINISHED"
    assert client.get_experiment(parent.info.experiment_id).name == name
    tags = parent.data.tags
    assert tags["ablations.sweep"] == name and tags["ablations.scale"] == "smoke"
    assert len(tags["ablations.spec_hash"]) == 16
    assert tags["mlflow.source.git.commit"] == tags["ablations.git_commit"] != ""
    assert parent.data.metrics["trials_total"] == 7

    kids = {r.info.run_name: r for r in children(client, outcome.parent_run_id)}
    assert len(kids) == 7 and all(r.info.status == "FINISHED" for r in kids.values())
    by_name = {r.name: r for r in outcome.records}
    for run_name, run in kids.items():
        rec = by_name[run_name]
        assert run.info.run_id == rec.run_id
        assert run.data.tags["ablations.trial_key"] == rec.key
        assert run.data.tags["ablations.stage"] == rec.stage
        assert run.data.tags["ablations.scale"] == "smoke"
        assert run.data.tags["mlflow.source.git.commit"] == tags["mlflow.source.git.commit"]
        result = json.loads(Path(client.download_artifacts(rec.run_id, "result.json", str(runs))).read_text())
        assert result == rec.result
        # measured in the worker: the step alone, not the run's wait for a CPU
        assert 0 <= run.data.metrics["step_seconds"] <= (run.info.end_time - run.info.start_time) / 1000
        assert run.info.start_time <= int(run.data.tags["ablations.step_started_ms"]) <= run.info.end_time
        assert rec.step_s is not None and 0 <= rec.step_s <= rec.duration_s  # the driver's view: launch to end

    data = kids[next(n for n in kids if n.startswith("data["))]
    assert data.data.params["n"] == "5" and data.data.params["seed"] == "0"
    assert data.data.params["n_written"] == "5" and data.data.params["meta.offset"] == "0.0"  # ctx.log_params
    assert "mean" in data.data.metrics
    assert {f.path for f in client.list_artifacts(data.info.run_id, "data")} == {"data/values.json"}
    assert by_name[data.info.run_name].result["cpus"] == 1

    train = kids["train[lr=0.5,seed=0]"]
    assert train.data.params["lr"] == "0.5"
    assert json.loads(train.data.tags["ablations.upstream"]) == {"data": data.data.tags["ablations.trial_key"]}
    loss = client.get_metric_history(train.info.run_id, "loss")
    assert [m.step for m in loss] == [0, 1]
    train_key = train.data.tags["ablations.trial_key"]
    assert json.loads((runs / "checkpoints" / train_key / "last.json").read_text())["loss"] == pytest.approx(
        by_name["train[lr=0.5,seed=0]"].result["loss"]
    )
    # The upstream artifact was fetched once into the cache, keyed by the upstream run id.
    assert (runs / "cache" / data.info.run_id / "data" / "values.json").is_file()

    evaluate = kids["evaluate[lr=0.1,seed=0]"]
    episodes = sorted(f.path for f in client.list_artifacts(evaluate.info.run_id, "episodes"))
    assert episodes == ["episodes/episode_000.rrd", "episodes/episode_001.rrd"]
    assert evaluate.data.tags["ablations.episodes"] == "2"

    table = outcome.summary.table("evaluate")
    assert table.param_columns == ("lr",)
    assert table.value_columns == ("score", "method")  # nested table; "lr" repeats the param; no _private
    assert [r.name for r in table.rows] == ["evaluate[lr=0.1,seed=0]", "evaluate[lr=0.5,seed=0]"]
    assert all(r.status == FINISHED for r in table.rows)
    # max_concurrent: 1 on train: its two trials never overlapped.
    spans = sorted((r.result["_started"], r.result["_ended"]) for r in outcome.records if r.stage == "train")
    assert spans[0][1] <= spans[1][0]
    train_table = outcome.summary.table("train")
    assert train_table.value_columns == ("loss", "lr_used", "epochs", "seed", "scale")
    assert outcome.summary.replay_run_id in {kids[n].info.run_id for n in kids if n.startswith("evaluate")}


def test_second_run_reuses_everything(main_sweep, mlflow_server: str, capsys: pytest.CaptureFixture[str]) -> None:
    study_file, runs, first = main_sweep
    capsys.readouterr()
    assert main(["sweep", str(study_file), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "reused 7 finished trials" in out and "ran 0" in out
    assert first.parent_run_id in out and "(reopened)" in out
    assert "evaluate[lr=0.5,seed=0]" in out and "ablations replay " in out

    again = run_sweep(load_study(study_file), tracking_uri=mlflow_server, runs_root=runs, console=Console(width=160))
    assert again.ran == 0 and again.reused == 7 and again.exit_code == 0
    assert all(r.status == REUSED for r in again.records)
    assert again.parent_run_id == first.parent_run_id
    assert again.summary == first.summary
    client = MlflowClient(mlflow_server)
    assert len(children(client, first.parent_run_id)) == 7
    assert client.get_run(first.parent_run_id).info.status == "FINISHED"
    # `ablations runs` reads the same table back from MLflow.
    parent_id, summary = compare(mlflow_server, load_study(study_file).name)
    assert parent_id == first.parent_run_id and summary == first.summary


def test_runs_command(main_sweep, capsys: pytest.CaptureFixture[str]) -> None:
    study_file, runs, first = main_sweep
    name = load_study(study_file).name
    capsys.readouterr()
    assert main(["runs", name]) == 0
    out = capsys.readouterr().out
    score = first.summary.table("evaluate").rows[0].values["score"]
    assert "evaluate[lr=0.1,seed=0]" in out and f"{score:.4g}" in out and first.parent_run_id in out
    assert main(["runs", f"no-such-sweep-{uuid.uuid4().hex[:6]}"]) == 2
    assert "no sweep named" in capsys.readouterr().err


def test_child_left_running_is_killed_and_rerun(main_sweep, mlflow_server: str) -> None:
    study_file, runs, first = main_sweep
    client = MlflowClient(mlflow_server)
    victim = next(r for r in first.records if r.name == "evaluate[lr=0.5,seed=0]")
    client.update_run(victim.run_id, status="RUNNING")  # as if the driver died while it ran
    again = run_sweep(load_study(study_file), tracking_uri=mlflow_server, runs_root=runs, console=Console(width=160))
    assert again.ran == 1 and again.reused == 6
    assert client.get_run(victim.run_id).info.status == "KILLED"
    rerun = next(r for r in again.records if r.name == victim.name)
    assert rerun.run_id != victim.run_id and client.get_run(rerun.run_id).info.status == "FINISHED"
    assert rerun.result == victim.result


def test_force_reruns_stage_and_downstream(main_sweep, mlflow_server: str) -> None:
    study_file, runs, _ = main_sweep
    before = {r.name: r.run_id for r in read_sweep(Tracker(mlflow_server), load_study(study_file).name)[1]}
    forced = run_sweep(
        load_study(study_file),
        tracking_uri=mlflow_server,
        runs_root=runs,
        force=["distill"],
        console=Console(width=160),
    )
    assert forced.exit_code == 0 and forced.ran == 4 and forced.reused == 3
    after = {r.name: r.run_id for r in forced.records}
    for name, run_id in after.items():
        if name.startswith(("data", "train")):
            assert run_id == before[name]
        else:
            assert run_id != before[name]
    # The next plain run reuses the newest finished runs, the forced ones.
    plain = run_sweep(load_study(study_file), tracking_uri=mlflow_server, runs_root=runs, console=Console(width=160))
    assert plain.ran == 0 and {r.name: r.run_id for r in plain.records} == after


FAILING = """\
name: {name}
stages:
  data:
    step: tests.toy_steps:make_data
    params: {{n: 3, salt: {salt}}}
  train:
    step: tests.toy_steps:train
    needs: [data]
    params: {{fail_at: 0.5, salt: {salt}}}
    grid: {{lr: [0.1, 0.5]}}
  distill:
    step: tests.toy_steps:distill
    needs: [train]
    params: {{salt: {salt}}}
  side:
    step: tests.toy_steps:summarize
    params: {{salt: {salt}}}
  crash:
    step: tests.toy_steps:flaky_crash
    params: {{salt: {salt}}}
    retries: 1
  raise_once:
    step: tests.toy_steps:flaky_raise
    params: {{salt: {salt}}}
    retries: 1
    retry_exceptions: [ValueError]
  broken:
    step: tests.toy_steps:not_a_dict
    params: {{salt: {salt}}}
summary: [distill, side, crash]
"""


def test_failure_fails_trial_and_dependants_only(
    tmp_path: Path, mlflow_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    salt = uuid.uuid4().hex[:8]
    name = f"toy-fail-{salt}"
    study_file = tmp_path / "failing.yaml"
    study_file.write_text(FAILING.format(name=name, salt=salt))
    capsys.readouterr()
    assert main(["sweep", str(study_file), "--runs-dir", str(tmp_path / "runs")]) == 1
    out = capsys.readouterr().out
    assert "failed: train[lr=0.5,seed=0]: ValueError: toy training diverged at lr=0.5" in out
    assert "skipped: distill[lr=0.5,seed=0] because train[lr=0.5,seed=0] failed" in out
    assert "failed: broken[seed=0]" in out and "returned list" in out

    client = MlflowClient(mlflow_server)
    parent, records = read_sweep(Tracker(mlflow_server), name)
    assert parent.info.status == "FAILED"
    assert parent.info.run_id in out
    status = {r.name: client.get_run(r.run_id).info.status for r in records}
    assert status == {
        "data[seed=0]": "FINISHED",
        "train[lr=0.1,seed=0]": "FINISHED",
        "train[lr=0.5,seed=0]": "FAILED",
        "distill[lr=0.1,seed=0]": "FINISHED",
        "distill[lr=0.5,seed=0]": "KILLED",
        "side[seed=0]": "FINISHED",
        "crash[seed=0]": "FINISHED",
        "raise_once[seed=0]": "FINISHED",
        "broken[seed=0]": "FAILED",
    }
    by_name = {r.name: r for r in records}
    failed = by_name["train[lr=0.5,seed=0]"]
    assert failed.run_id in out
    error = Path(client.download_artifacts(failed.run_id, "error.txt", str(tmp_path))).read_text()
    assert "Traceback" in error and "toy training diverged" in error and "toy_steps.py" in error
    skipped = client.get_run(by_name["distill[lr=0.5,seed=0]"].run_id)
    assert skipped.data.tags["ablations.skipped_because"] == "train[lr=0.5,seed=0]"
    # A lost worker was retried (max_retries) and resumed from its checkpoint dir; so was a listed exception.
    assert by_name["crash[seed=0]"].result == {"attempts": 2}
    assert by_name["raise_once[seed=0]"].result == {"attempts": 2}

    # Running it again resumes: only the failed trials (and their dependants) are tried again.
    capsys.readouterr()
    assert main(["sweep", str(study_file), "--runs-dir", str(tmp_path / "runs")]) == 1
    out = capsys.readouterr().out
    assert "reused 6 finished trials, ran 2, failed 2, skipped 1" in out


def test_trial_context_satisfies_the_step_protocol(tmp_path: Path, mlflow_server: str) -> None:
    from ablations.context import TrialContext
    from ablations.trialtask import TrialTask
    from ablations.upstream import UpstreamInfo

    from grasping.context import StepContext, Upstream

    up = UpstreamInfo(stage="data", key="k0", run_id="r0", params={"n": 1, "seed": 0}, result={"n": 1})
    task = TrialTask(
        key="k1",
        stage="train",
        step="tests.toy_steps:train",
        params={"lr": 0.1},
        seed=3,
        scale="cpu",
        cpus=2,
        run_id="r1",
        tracking_uri=mlflow_server,
        runs_root=str(tmp_path),
        upstream={"data": up},
    )
    ctx = TrialContext(task)
    try:
        assert isinstance(ctx, StepContext) and isinstance(ctx.upstream("data"), Upstream)
        assert (ctx.seed, ctx.scale, ctx.cpus) == (3, "cpu", 2)
        assert ctx.checkpoint_dir == tmp_path / "checkpoints" / "k1" and ctx.checkpoint_dir.is_dir()
        assert ctx.workdir.is_dir() and ctx.workdir != ctx.checkpoint_dir
        assert ctx.upstream("data").params == {"n": 1, "seed": 0}
        assert ctx.map(str, [1, 2], num_workers=4) == ["1", "2"]
        with pytest.raises(KeyError, match="does not need 'proxy'; it needs: data"):
            ctx.upstream("proxy")
    finally:
        ctx.close()
    assert not ctx.workdir.exists()
