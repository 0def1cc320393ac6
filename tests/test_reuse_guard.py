"""Reuse cannot be poisoned: only trial runs of the platform's experiments whose artifacts verify are reused.

Real Ray, the real MLflow server, toy steps. Before the fix a FINISHED run with a matching
``ablations.trial_key`` in any experiment was reused: a planted run with a made-up ``result.json`` came
back as the trial's result, and so did a result rewritten after its run finished.
"""

from __future__ import annotations

import io
import json
import uuid
from pathlib import Path

import pytest
from ablations.manifest import MANIFEST_ARTIFACT, TAG_MANIFEST, write_manifest
from ablations.plan import build_plan
from ablations.spec import load_study
from ablations.sweep import SweepOutcome, run_sweep
from ablations.track import FINISHED, TAG_KEY, TAG_ROLE, TAG_STAGE, TAG_SWEEP, Tracker
from mlflow import MlflowClient
from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository
from rich.console import Console

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")

STUDY = """\
name: {name}
stages:
  data:
    step: tests.toy_steps:make_data
    params: {{n: 4, salt: {salt}}}
  train:
    step: tests.toy_steps:train
    needs: [data]
    params: {{lr: 0.5, epochs: 1, salt: {salt}}}
"""


def _study(tmp_path: Path) -> Path:
    salt = uuid.uuid4().hex[:8]
    path = tmp_path / "reuse.yaml"
    path.write_text(STUDY.format(name=f"toy-reuse-{salt}", salt=salt))
    return path


def _sweep(study_file: Path, runs: Path, uri: str) -> tuple[SweepOutcome, str]:
    """One sweep; its outcome and what it printed."""
    out = io.StringIO()
    outcome = run_sweep(load_study(study_file), tracking_uri=uri, runs_root=runs, console=Console(file=out, width=400))
    assert outcome.exit_code == 0
    return outcome, out.getvalue()


def _by_stage(outcome: SweepOutcome) -> dict:
    return {r.stage: r for r in outcome.records}


def _plant(
    client: MlflowClient, experiment_id: str, *, key: str, stage: str, sweep: str, result: dict, manifest: bool
) -> str:
    """A FINISHED run that looks like a trial of ``key`` (tags, result, with ``manifest`` a consistent one)."""
    run = client.create_run(experiment_id, tags={TAG_KEY: key, TAG_ROLE: "trial", TAG_STAGE: stage, TAG_SWEEP: sweep})
    run_id = run.info.run_id
    client.log_text(run_id, json.dumps(result, indent=1), "result.json")
    if manifest:
        write_manifest(client=client, run_id=run_id)
    client.set_terminated(run_id, status="FINISHED")
    return run_id


def test_a_verified_run_is_reused_and_so_is_one_from_before_digests(tmp_path: Path, mlflow_server: str) -> None:
    """A finished run is reused with its digests checked; a bad newer run of its key does not hide it; a
    run from before manifests (no tag) is still reused in a platform experiment, with one line saying so
    (refusing those would retrain every earlier study)."""
    study_file, runs = _study(tmp_path), tmp_path / "runs"
    first, _ = _sweep(study_file, runs, mlflow_server)
    client = MlflowClient(mlflow_server)
    data = _by_stage(first)["data"]
    # The worker logged the manifest: every artifact with its size, what it uploaded with its digest.
    tag = client.get_run(data.run_id).data.tags[TAG_MANIFEST]
    manifest = json.loads(Path(client.download_artifacts(data.run_id, MANIFEST_ARTIFACT, str(tmp_path))).read_text())
    assert len(tag) == 64 and set(manifest["files"]) == {"result.json", "data/values.json"}
    assert all(len(entry["sha256"]) == 64 and entry["size"] > 0 for entry in manifest["files"].values())

    again, printed = _sweep(study_file, runs, mlflow_server)
    assert again.reused == 2 and again.ran == 0
    assert [r.result for r in again.records] == [r.result for r in first.records]
    assert "not reusing" not in printed and "before content digests" not in printed

    # A newer run in the study's own experiment claiming a digest it does not have: refused, and the
    # trial's earlier, verified run reused instead of recomputing it.
    fake = _plant(
        client,
        first.experiment_id,
        key=data.key,
        stage="data",
        sweep=load_study(study_file).name,
        result={"n": 4, "mean": 0.99},
        manifest=False,
    )
    client.set_tag(fake, TAG_MANIFEST, "0" * 64)
    third, printed = _sweep(study_file, runs, mlflow_server)
    assert third.reused == 2 and _by_stage(third)["data"].run_id == data.run_id
    assert _by_stage(third)["data"].result == data.result
    line = next(ln for ln in printed.splitlines() if fake in ln)
    assert f"no readable {MANIFEST_ARTIFACT}" in line and f"reusing run {data.run_id} instead" in line
    client.delete_run(fake)

    for rec in first.records:
        client.delete_tag(rec.run_id, TAG_MANIFEST)
    # An experiment made before the platform tagged its own: recognised by its sweep's parent run.
    client.delete_experiment_tag(first.experiment_id, "ablations.experiment")
    assert Tracker(mlflow_server).experiment_id(load_study(study_file).name, create=False) == first.experiment_id
    legacy, printed = _sweep(study_file, runs, mlflow_server)
    assert legacy.reused == 2 and [r.run_id for r in legacy.records] == [r.run_id for r in first.records]
    assert "2 reused runs finished before content digests were logged" in printed and "not reusing" not in printed


def test_a_planted_run_of_another_experiment_is_not_reused(tmp_path: Path, mlflow_server: str) -> None:
    study_file, runs = _study(tmp_path), tmp_path / "runs"
    study = load_study(study_file)
    keys = {t.stage: t.key for t in build_plan(study)}
    client = MlflowClient(mlflow_server)
    other = client.create_experiment(f"planted-{uuid.uuid4().hex[:8]}")
    # As the probe did: tags of a trial and a made-up result, no digest ...
    fake_data = _plant(
        client,
        other,
        key=keys["data"],
        stage="data",
        sweep=study.name,
        result={"n": 4, "mean": 0.99, "cpus": 1, "pid": 0},
        manifest=False,
    )
    # ... and one with a manifest consistent with its fake result: the experiment alone refuses it.
    fake_train = _plant(
        client,
        other,
        key=keys["train"],
        stage="train",
        sweep=study.name,
        result={"loss": 0.01, "lr_used": 0.5},
        manifest=True,
    )

    outcome, printed = _sweep(study_file, runs, mlflow_server)
    by_stage = _by_stage(outcome)
    assert outcome.reused == 0 and outcome.ran == 2
    assert all(r.status == FINISHED and r.run_id not in (fake_data, fake_train) for r in outcome.records)
    assert by_stage["data"].result["mean"] != 0.99 and by_stage["data"].result["pid"] > 0  # computed for real
    assert by_stage["train"].result["loss"] != 0.01 and "_started" in by_stage["train"].result
    for planted in (fake_data, fake_train):
        line = next(ln for ln in printed.splitlines() if planted in ln)
        assert "warning" in line and "which no sweep of this platform made" in line and "computed again" in line


def test_a_changed_result_or_a_missing_artifact_is_not_reused(tmp_path: Path, mlflow_server: str) -> None:
    study_file, runs = _study(tmp_path), tmp_path / "runs"
    first, _ = _sweep(study_file, runs, mlflow_server)
    client = MlflowClient(mlflow_server)
    data, train = _by_stage(first)["data"], _by_stage(first)["train"]
    client.log_text(train.run_id, json.dumps({**train.result, "loss": 0.0}, indent=1), "result.json")
    get_artifact_repository(client.get_run(data.run_id).info.artifact_uri).delete_artifacts("data/values.json")

    again, printed = _sweep(study_file, runs, mlflow_server)
    assert again.reused == 0 and again.ran == 2
    redone = _by_stage(again)
    assert all(r.status == FINISHED for r in again.records)
    assert redone["train"].run_id != train.run_id and redone["data"].run_id != data.run_id
    assert redone["train"].result["loss"] == pytest.approx(train.result["loss"]) != 0.0
    line = next(ln for ln in printed.splitlines() if train.run_id in ln)
    assert "result.json does not match the digest in its manifest" in line and "computed again" in line
    line = next(ln for ln in printed.splitlines() if data.run_id in ln)
    assert f"not reusing run {data.run_id} for data" in line and "data/values.json is missing" in line
