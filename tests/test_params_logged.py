"""Every run logs its whole configuration as MLflow params (issue 17): its own params, the grid values it
inherits from its upstream trials and the settings of its scale that its step reads, read back through
the real server's REST API; the experiment opens in MLflow's classic ML view; keys are untouched."""

from __future__ import annotations

import hashlib
import json
import urllib.parse
import urllib.request
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
from ablations.environment import ENVIRONMENT_ARTIFACT, TAG_ENV
from ablations.plan import build_plan, step_scale_description, trial_key
from ablations.runconfig import KEY_MAX, bounded_key, mlflow_params
from ablations.spec import load_study
from ablations.track import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG
from mlflow import MlflowClient

from tests.toy_lineage import LONG_KEY, LONG_VALUE, SETTINGS, lineage_sweep

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")


def rest(uri: str, endpoint: str, **query: str) -> dict[str, Any]:
    """GET an MLflow REST endpoint of the test's server (what the UI and any client read)."""
    url = f"{uri}/api/2.0/mlflow/{endpoint}?{urllib.parse.urlencode(query)}"
    with urllib.request.urlopen(url, timeout=30) as response:
        return json.loads(response.read())


def params_of(uri: str, run_id: str) -> dict[str, str]:
    run = rest(uri, "runs/get", run_id=run_id)["run"]
    return {p["key"]: p["value"] for p in run["data"].get("params", [])}


@pytest.fixture(scope="module")
def lineage(mlflow_server: str) -> Any:
    study_file, _, outcome = lineage_sweep(mlflow_server)
    assert outcome.exit_code == 0, [r.error for r in outcome.records]
    return build_plan(load_study(study_file)), outcome


def test_student_run_has_inherited_grid_values_and_scale_settings(lineage: Any, mlflow_server: str) -> None:
    plan, outcome = lineage
    runs = {r.key: r.run_id for r in outcome.records}
    students = plan.of_stage("student")
    assert len(students) == 4
    for student in students:
        logged = params_of(mlflow_server, runs[student.key])
        teacher, pseudo = plan[student.lineage["teacher"]], plan[student.lineage["pseudo"]]
        # Grid values of its lineage, as MLflow's compare and parallel coordinates need them.
        assert logged["label_fraction"] == json.dumps(teacher.params["label_fraction"])
        assert logged["angles_sampled"] == json.dumps(pseudo.params["angles_sampled"])
        assert logged["top_n"] == "2" and logged["seed"] == "0"
        # The scale's settings its step reads (the toy module's describe_scale), prefixed.
        for name, value in SETTINGS["smoke"].items():
            assert logged[f"scale.{name}"] == (value if isinstance(value, str) else json.dumps(value))
        # MLflow's limits: a 7000-character value is cut to 6000, a 300-character key bounded.
        assert len(logged["note"]) <= 6000 and logged["note"].endswith("…") and len(logged["note"]) < LONG_VALUE
        assert LONG_KEY not in logged and logged[bounded_key(LONG_KEY)] == "1"


def test_each_run_logs_only_what_its_stage_reads(lineage: Any, mlflow_server: str) -> None:
    plan, outcome = lineage
    runs = {r.key: r.run_id for r in outcome.records}
    teacher = params_of(mlflow_server, runs[plan.of_stage("teacher")[0].key])
    assert "angles_sampled" not in teacher and teacher["label_fraction"] in ("0.25", "1.0")
    pseudo = params_of(mlflow_server, runs[plan.of_stage("pseudo")[0].key])
    # The labeller reads the scale's net settings only (the toy's describe_scale), and inherits the teacher's grid.
    assert "scale.net.width" in pseudo and "scale.train.lr" not in pseudo and "label_fraction" in pseudo


def test_every_run_names_the_environment_it_ran_in(lineage: Any, mlflow_server: str) -> None:
    """The parent run holds the installed packages (environment.txt) and it and every trial run the digest
    of that list, so runs made on machines with another pybullet or numpy can be told apart."""
    _, outcome = lineage
    parent = rest(mlflow_server, "runs/get", run_id=outcome.parent_run_id)["run"]
    text = MlflowClient(mlflow_server).download_artifacts(outcome.parent_run_id, ENVIRONMENT_ARTIFACT)
    lines = Path(text).read_text().splitlines()
    assert lines[0].startswith("python==3.11.")
    versions = dict(line.split("==", 1) for line in lines)
    assert versions["torch"] == metadata.version("torch") and versions["pybullet"] == metadata.version("pybullet")
    digest = hashlib.sha256(Path(text).read_text().encode()).hexdigest()[:16]
    tags = {t["key"]: t["value"] for t in parent["data"]["tags"]}
    assert tags[TAG_ENV] == digest
    for record in outcome.records:
        run = rest(mlflow_server, "runs/get", run_id=record.run_id)["run"]
        assert {t["key"]: t["value"] for t in run["data"]["tags"]}[TAG_ENV] == digest, record.stage


def test_experiment_opens_in_the_classic_ml_view(lineage: Any, mlflow_server: str) -> None:
    plan, _ = lineage
    experiment = rest(mlflow_server, "experiments/get-by-name", experiment_name=plan.study.name)["experiment"]
    tags = {t["key"]: t["value"] for t in experiment.get("tags", [])}
    assert tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND == "custom_model_development"


def test_logged_settings_never_enter_trial_keys(lineage: Any) -> None:
    plan, _ = lineage
    for trial in plan:
        # The toy module describes its scale but has no fingerprint: its keys are the plain hash.
        assert step_scale_description(trial.step, trial.scale)
        assert trial.key == trial_key(
            step=trial.step,
            params=trial.params,
            seed=trial.seed,
            scale=trial.scale,
            upstream_keys=list(trial.upstream.values()),
        )


def test_mlflow_limits_on_keys_and_values() -> None:
    long = "a." * 200
    params = mlflow_params({long + "x": 1, long + "y": 2, "v": "z" * 9000, "nested": {"list": [1, 2]}})
    assert all(len(k) <= KEY_MAX for k in params) and len(params) == 4  # two long keys stay two
    assert len(params["v"]) == 6000 and params["nested.list"] == "[1, 2]"


def test_grasping_describes_exactly_what_its_fingerprint_hashes() -> None:
    from grasping import studies
    from grasping.presets import scale

    for step, fn in vars(studies).items():
        if not hasattr(fn, "scale_parts"):  # the steps: each declares what of the scale it reads
            continue
        for name in ("smoke", "cpu", "paper"):
            described = studies.describe_scale(name, step)
            read = {"name", *fn.scale_parts} | ({"step_version"} if step in studies._STEP_VERSIONS else set())
            assert {k.split(".")[0] for k in described} == read, (step, name)
            assert all(isinstance(v, (str, int, float, bool)) or v is None for v in described.values())
    student = dict(step_scale_description("grasping.studies:train_student", "paper"))
    assert student["student_train.lr"] == scale("paper").student_train.lr and "proxy_train.lr" not in student
    assert "student_train.epochs" not in dict(step_scale_description("grasping.studies:train_teacher", "paper"))
