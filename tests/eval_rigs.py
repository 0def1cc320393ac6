"""Helpers for the simulated-evaluation tests: small untrained models, and a worker that dies once.

Importable by Ray workers (the tests package is on their PYTHONPATH), so a pool actor can run them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from grasping.evaluation import EpisodeJob, EvalSetup, EvalWorker, JobResult
from grasping.learning.config import NetConfig
from grasping.learning.persist import save_model
from grasping.nets import RotationNet
from grasping.sim.config import SimConfig


def model_bytes(tmp: Path, *, seed: int, name: str) -> bytes:
    """An untrained smoke-scale grasp network's model file (its picks are as real as a trained one's)."""
    torch.manual_seed(seed)
    net = RotationNet.from_config(NetConfig.preset("smoke", role="grasp"))
    path = save_model(net, tmp / f"{name}.pt", meta={"role": name, "scale": "smoke"})
    return path.read_bytes()


def smoke_setup(tmp: Path, *, seed: int = 0) -> EvalSetup:
    """Two untrained models in the smoke cell."""
    return EvalSetup(
        sim=SimConfig.preset("smoke"),
        seed=seed,
        n_angles=64,
        n_angles_deploy=16,
        models={
            "teacher": model_bytes(tmp, seed=1, name="teacher"),
            "student": model_bytes(tmp, seed=2, name="student"),
        },
    )


class DiesOnceWorker(EvalWorker):
    """Runs episode ``victim`` of ``model`` to its end, then kills its own process the first time (the
    result is lost with the actor); every attempt is logged to ``log_dir``."""

    def __init__(self, setup: EvalSetup, *, log_dir: str = "", victim: int = 1, model: str = "teacher") -> None:
        super().__init__(setup)
        self.log_dir, self.victim, self.model = log_dir, victim, model

    def __getstate__(self) -> dict[str, Any]:
        return {"setup": self.setup, "log_dir": self.log_dir, "victim": self.victim, "model": self.model}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["setup"], log_dir=state["log_dir"], victim=state["victim"], model=state["model"])

    def __call__(self, job: Any) -> JobResult:
        out = super().__call__(job)
        if isinstance(job, EpisodeJob):
            with open(Path(self.log_dir) / "attempts.txt", "a") as f:
                f.write(f"{job.model} {job.episode} {os.getpid()}\n")
            marker = Path(self.log_dir) / "killed"
            if job.model == self.model and job.episode == self.victim and not marker.exists():
                marker.write_text(str(os.getpid()))
                os._exit(1)
        return out
