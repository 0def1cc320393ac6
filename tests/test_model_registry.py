"""Models and datasets in MLflow (issue 17): a smoke sweep of the real steps logs each network as an MLflow
model and registers it as ``<study>-<stage>@<alias>``; the alias resolves to its run's model, an evaluation
stage judges ``models:/NAME@ALIAS`` and a cell booking by alias starts; an unknown alias is refused with its
field; the student's run has the Parquet datasets it trained on as dataset inputs, digests matching.
Real local Ray, real ``mlflow server`` (the session fixtures), real pybullet and torch."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
import torch
from ablations.cli import main
from ablations.datasets import CONTEXT_TAG, INPUT, PRODUCED, parquet_digest
from ablations.registry import TAG_MODEL, alias_codes, alias_for, parse_alias_ref, registered_name
from ablations.spec import SpecError, load_study
from ablations.sweep import run_sweep
from cellbook.cellclient import CellClient, CellServiceError
from cellbook.cellconfig import CellServiceConfig
from cellbook.cellservice import CellService
from mlflow import MlflowClient
from rich.console import Console

from grasping.learning.persist import load_model
from tests.cell_rigs import wait_until

pytestmark = pytest.mark.usefixtures("ray_session")
REPO = Path(__file__).resolve().parents[1]
REAL_EVAL = REPO / "experiments" / "real_eval.yaml"

TRAIN = """\
name: {name}
scale: smoke
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {{n_human: 40, n_robot: 60}}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
    params: {{epochs: 1}}
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    params: {{epochs: 1}}
    grid: {{label_fraction: [0.5]}}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {{angles_sampled: 4, top_n: 1, engine: inline}}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {{epochs: 1}}
"""

JUDGE = """\
name: {name}
scale: smoke
seeds: [0]
stages:
  evaluate:
    step: grasping.studies:evaluate_in_sim
    params: {{mode: episodes, picks: 3, record_episodes: 0, models: [{models}]}}
"""


def _study(tmp: Path, text: str, **fmt: str) -> Any:
    path = tmp / f"{fmt['name']}.yaml"
    path.write_text(text.format(**fmt))
    return load_study(path)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, mlflow_server: str) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("registry")
    name = f"registry-{uuid.uuid4().hex[:6]}"
    study = _study(tmp, TRAIN, name=name)
    out = run_sweep(study, tracking_uri=mlflow_server, runs_root=tmp / "runs", console=Console(width=160))
    assert out.exit_code == 0, [r.error for r in out.failed]
    runs = {r.stage: r.run_id for r in out.records}
    labels = {r.stage: r.labels for r in out.records}
    return {"study": name, "runs": runs, "labels": labels, "tmp": tmp, "file": study.path}


def test_the_alias_of_a_smoke_sweeps_model_resolves_to_its_runs_model(
    trained: dict[str, Any], mlflow_server: str, tmp_path: Path
) -> None:
    import mlflow.pytorch

    client = MlflowClient(mlflow_server)
    study, runs = trained["study"], trained["runs"]
    # label_fraction=0.5, seed 0: shortened by the code grasping's step module declares, not the platform
    assert alias_for(trained["labels"]["student"]) == "label_fraction0_5"
    assert alias_for(trained["labels"]["student"], codes=alias_codes(["grasping.studies:train_student"])) == "f0_5"
    for stage in ("proxy", "teacher", "student"):
        name = registered_name(study=study, stage=stage)
        alias = "base" if stage == "proxy" else "f0_5"
        version = client.get_model_version_by_alias(name, alias)
        assert version.run_id == runs[stage]
        assert version.source == client.get_run(runs[stage]).data.tags[TAG_MODEL]  # the run's logged model
    # as the issue writes it (a dot, which an MLflow alias may not hold), the same version
    ref = parse_alias_ref(f"models:/{study}-student@f0.5")
    assert ref is not None and (ref.name, ref.alias) == (f"{study}-student", "f0_5")
    # the MLflow model is the same network as the run's model/model.pt, with what a loader needs
    uri = f"models:/{study}-student@f0_5"
    (tmp_path / "mlflow").mkdir()
    loaded = mlflow.pytorch.load_model(uri, dst_path=str(tmp_path / "mlflow"))
    local = client.download_artifacts(runs["student"], "model/model.pt", str(tmp_path))
    own = load_model(local)
    assert loaded.state_dict().keys() == own.state_dict().keys()
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in own.state_dict().items())
    info = mlflow.models.get_model_info(uri)
    assert info.metadata["model_file"] == "model/model.pt" and info.metadata["meta"]["role"] == "student"
    assert info.metadata["net_config"]["architecture"] == own.config.architecture
    assert [s.name for s in info.signature.inputs.inputs] == ["depth", "angle_indices"]
    # a resumed sweep reuses every trial and registers nothing again
    again = run_sweep(
        load_study(trained["file"]),
        tracking_uri=mlflow_server,
        runs_root=trained["tmp"] / "runs",
        console=Console(width=160),
    )
    assert again.exit_code == 0 and again.ran == 0
    assert len(client.search_model_versions(f"name = '{study}-student'")) == 1


def test_a_student_run_has_its_parquet_datasets_as_inputs(
    trained: dict[str, Any], mlflow_server: str, tmp_path: Path
) -> None:
    client = MlflowClient(mlflow_server)
    runs = trained["runs"]

    def inputs(run_id: str) -> dict[str, tuple[str, str, str]]:
        found = {}
        for di in client.get_run(run_id).inputs.dataset_inputs:
            context = {t.key: t.value for t in di.tags}.get(CONTEXT_TAG, "")
            found[di.dataset.name] = (di.dataset.digest, di.dataset.source, context)
        return found

    data = client.download_artifacts(runs["data"], "dataset", str(tmp_path / "data"))
    labels = client.download_artifacts(runs["pseudo_labels"], "labels", str(tmp_path / "labels"))
    student = inputs(runs["student"])
    assert student["dataset"][0] == parquet_digest(Path(data)) and student["dataset"][2] == INPUT
    assert runs["data"] in student["dataset"][1]
    assert student["labels"][0] == parquet_digest(Path(labels)) and runs["pseudo_labels"] in student["labels"][1]
    # the same dataset, by name and digest, on the run that made it
    assert inputs(runs["data"])["dataset"] == (student["dataset"][0], student["dataset"][1], PRODUCED)
    assert inputs(runs["pseudo_labels"])["labels"][2] == PRODUCED


def test_an_evaluation_stage_judges_a_registered_model_and_names_an_unknown_one(
    trained: dict[str, Any], mlflow_server: str, tmp_path: Path
) -> None:
    study = trained["study"]
    ref = f"models:/{study}-teacher@f0.5"
    judge = _study(tmp_path, JUDGE, name=f"{study}-judge", models=ref)
    out = run_sweep(judge, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160))
    assert out.exit_code == 0, [r.error for r in out.failed]
    (rec,) = out.records
    label = f"{study}-teacher:f0_5"
    assert rec.result["models"] == [label] and rec.result[f"{label}_attempts"] == 3
    tags = MlflowClient(mlflow_server).get_run(rec.run_id).data.tags
    assert tags[f"ablations.registered.{label}"].startswith(trained["runs"]["teacher"])
    ghost = _study(tmp_path, JUDGE, name=f"{study}-ghost", models=f"models:/{study}-teacher@f0.9")
    out = run_sweep(ghost, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160))
    (failed,) = out.failed
    assert "evaluate_in_sim models[0]" in failed.error and f"models:/{study}-teacher@f0.9" in failed.error
    assert "its aliases: f0_5" in failed.error
    # a reference that is no alias at all is refused when the study file loads, with the field
    with pytest.raises(SpecError, match=r"models\[0\].*models:/NAME@ALIAS"):
        _study(tmp_path, JUDGE, name=f"{study}-bad", models=f"models:/{study}-teacher")


def test_a_booking_by_alias_starts_and_an_unknown_alias_is_refused_with_its_field(
    trained: dict[str, Any], mlflow_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = trained["study"]
    config = CellServiceConfig(
        book=tmp_path / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        studies=[REAL_EVAL],
        port=0,
        actor_name=f"cell-{uuid.uuid4().hex[:6]}",
        stop_margin_s=0.0,
        min_slot_s=1,
        poll_s=0.1,
        operators=["olga"],
    )
    with CellService(config, tracking_uri=mlflow_server, runs_root=tmp_path / "runs") as service:
        now = datetime.now(UTC)
        CellClient(service.url, user="olga").open_window(start=now, end=now + timedelta(hours=1))
        alice = CellClient(service.url, user="alice")
        ghost = f"models:/{study}-student@f0.7"
        with pytest.raises(CellServiceError) as refused:
            alice.book(
                study="real_eval",
                models=[f"teacher=models:/{study}-teacher@f0.5", f"student={ghost}"],
                start=now + timedelta(minutes=30),
                length_s=60,
                picks=2,
            )
        e = refused.value
        assert (e.status, e.reason, e.field) == (409, "unknown_model", "models")
        assert "models[1]" in e.message and repr(ghost) in e.message and "its aliases: f0_5" in e.message
        # the CLI: one line naming the field and the value, exit 2
        code = main(
            [
                "cell",
                "book",
                "real_eval",
                "--models",
                f"models:/{study}-nobody@f1",
                "--start",
                "now+30m",
                "--length",
                "1m",
                "--picks",
                "2",
                "--url",
                service.url,
                "--user",
                "alice",
            ]
        )
        err = capsys.readouterr().err
        assert (
            code == 2
            and "unknown_model" in err
            and "models[0]" in err
            and f"no registered model '{study}-nobody'" in err
        )
        assert alice.bookings() == []  # the book stays as it was
        # a booking by alias starts: its job picks with the models the aliases name
        b = alice.book(
            study="real_eval",
            models=[f"models:/{study}-teacher@f0.5", f"models:/{study}-student@f0.5"],
            start=now + timedelta(seconds=1),
            length_s=600,
            picks=2,
        )
        wait_until(
            lambda: alice.job(b["job_id"])["progress"].get("picks_done", 0) >= 1,
            timeout_s=300,
            what="a pick of the job",
        )
        wait_until(
            lambda: service.runner.current is None and service.runner.outcomes, timeout_s=300, what="the job to end"
        )
    (outcome,) = service.runner.outcomes
    assert outcome.error is None and outcome.state == "done", outcome
    params = MlflowClient(mlflow_server).get_run(outcome.run_id).data.params
    runs = trained["runs"]
    assert params["model_runs.teacher"] == runs["teacher"] and params["model_runs.student"] == runs["student"]


def test_alias_codes_come_from_the_step_modules_and_must_agree(tmp_path: Path, monkeypatch) -> None:
    """A module without codes shortens nothing; a code that is not a name, or two modules that give one
    parameter two codes, is refused naming the module and the parameter."""
    for name, body in (
        ("codes_plain", "def step(ctx):\n    return {}\n"),
        ("codes_a", "ALIAS_CODES = {'lr': 'l'}\ndef step(ctx):\n    return {}\n"),
        ("codes_b", "ALIAS_CODES = {'lr': 'x'}\n"),
        ("codes_bad", "ALIAS_CODES = {'lr': ''}\n"),
    ):
        (tmp_path / f"{name}.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    assert alias_codes(["codes_plain:step"]) == {}
    assert alias_for({"lr": 0.1, "seed": 2}, codes=alias_codes(["codes_plain:step", "codes_a:step"])) == "l0_1-s2"
    with pytest.raises(TypeError, match=r"codes_b.ALIAS_CODES: 'lr' -> 'x', another module says 'l'"):
        alias_codes(["codes_a:step", "codes_b:step"])
    with pytest.raises(TypeError, match=r"codes_bad.ALIAS_CODES = \{'lr': ''\}"):
        alias_codes(["codes_bad:step"])
