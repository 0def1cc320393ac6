"""``ctx.log_model``: a step logs a real torch model into its trial's run, and it loads back."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from ablations.spec import load_study
from ablations.sweep import run_sweep
from mlflow import MlflowClient
from rich.console import Console

pytestmark = pytest.mark.usefixtures("ray_session")

STUDY = """\
name: {name}
stages:
  model:
    step: tests.toy_steps:log_tiny_model
    params: {{salt: {salt}}}
"""


def test_a_step_logs_a_torch_model_into_its_run(tmp_path: Path, mlflow_server: str) -> None:
    import mlflow.pytorch
    import torch

    salt = uuid.uuid4().hex[:8]
    study_file = tmp_path / "model.yaml"
    study_file.write_text(STUDY.format(name=f"toy-model-{salt}", salt=salt))
    out = run_sweep(
        load_study(study_file), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160)
    )
    assert out.exit_code == 0
    (rec,) = out.records
    uri = rec.result["model_uri"]
    assert uri.startswith("models:/")
    client = MlflowClient(mlflow_server)
    model_id = uri.removeprefix("models:/")
    logged = client.get_logged_model(model_id)
    assert logged.name == "tiny" and logged.source_run_id == rec.run_id
    assert client.get_run(rec.run_id).info.status == "FINISHED"
    (tmp_path / "model").mkdir()
    loaded = mlflow.pytorch.load_model(uri, dst_path=str(tmp_path / "model"))
    assert isinstance(loaded, torch.nn.Linear)
    assert float(loaded.weight.detach().sum()) == pytest.approx(rec.result["weight_sum"])
