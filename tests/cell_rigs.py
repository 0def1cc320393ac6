"""Cells for the hardware-actor and cell-service tests, built from plain keyword arguments inside the actor.

- ``sim_cell``: the real pybullet cell at a preset with field overrides (a cell service config can only
  pass JSON, and ``SimCell`` takes a ``SimConfig``).
- ``GatedCell``: a fault drill whose picks wait while a ``hold`` file exists in ``gate_dir`` (and say so
  by writing ``entered``), so a test can look at the actor while a motion is truly running.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from grasping.real.drill import FaultDrill
from grasping.sim.cell import SimCell
from grasping.sim.config import SimConfig
from grasping.types import Grasp, PickOutcome


def sim_cell(*, preset: str = "smoke", seed: int = 0, **overrides: Any) -> SimCell:
    return SimCell(SimConfig.preset(preset, **overrides), seed=seed)


class GatedCell(FaultDrill):
    def __init__(self, *, gate_dir: str, max_hold_s: float = 120.0, **drill: Any) -> None:
        super().__init__(**drill)
        self.gate = Path(gate_dir)
        self.max_hold_s = max_hold_s

    def pick(self, grasp: Grasp) -> PickOutcome:
        if (self.gate / "hold").exists():
            (self.gate / "entered").write_text("1")
            deadline = time.monotonic() + self.max_hold_s
            while (self.gate / "hold").exists() and time.monotonic() < deadline:
                time.sleep(0.02)
        return super().pick(grasp)


_TRAINED: dict[tuple[str, ...], dict[str, Path]] = {}


def train_tiny_models(root: Path, *, names: tuple[str, ...] = ("teacher", "student")) -> dict[str, Path]:
    """Smoke-scale grasp networks trained for one epoch on a few oracle picks (one seed per name); trained
    once per test session (the first caller's ``root`` keeps them), as training is the slow part."""
    if names in _TRAINED and all(p.exists() for p in _TRAINED[names].values()):
        return dict(_TRAINED[names])
    from dataclasses import replace

    import torch

    from grasping.data import read_dataset, write_dataset
    from grasping.data.torch_dataset import GraspDataset
    from grasping.episode import collect_attempts
    from grasping.learning.persist import save_model
    from grasping.learning.training import train_teacher
    from grasping.presets import scale

    torch.set_num_threads(1)
    sc = scale("smoke")
    attempts = collect_attempts(config=sc.sim, seed=0, n_attempts=12, labeller="human")
    write_dataset(root / "dataset", attempts, workspace=sc.sim.workspace, n_angles=sc.n_angles)
    data = GraspDataset(read_dataset(root / "dataset", load_rgb=False), n_angles=sc.n_angles, augment=None, seed=0)
    out = {}
    for i, name in enumerate(names):
        model, _ = train_teacher(
            data, net_config=sc.grasp_net, train_config=replace(sc.grasp_train, epochs=1), seed=i, progress=False
        )
        out[name] = save_model(model, root / name / "model.pt", meta={"role": name})
    _TRAINED[names] = dict(out)
    return out


def log_model_runs(
    tracking_uri: str, paths: dict[str, Path], *, experiment: str = "cell-test-models"
) -> dict[str, str]:
    """One MLflow run per model, holding it at ``model/model.pt`` as a training trial would; name -> run id."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    exp_id = exp.experiment_id if exp is not None else client.create_experiment(experiment)
    out = {}
    for name, path in paths.items():
        run = client.create_run(exp_id, tags={"ablations.stage": name}, run_name=name)
        client.log_artifact(run.info.run_id, str(path), "model")
        client.set_terminated(run.info.run_id)
        out[name] = run.info.run_id
    return out


def wait_until(predicate: Any, *, timeout_s: float = 120.0, poll_s: float = 0.1, what: str = "condition") -> Any:
    """Poll ``predicate()`` until it returns a truthy value (returned); fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll_s)


class JumpClock:
    """The system clock (UTC) that a test can move forward, to end a slot at a chosen moment of a job."""

    def __init__(self) -> None:
        self.offset = timedelta(0)

    def __call__(self) -> datetime:
        return datetime.now(UTC) + self.offset

    def jump_to(self, when: datetime) -> None:
        self.offset += max(when - self(), timedelta(0))
