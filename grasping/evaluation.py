"""Judging grasp networks by picks in the pybullet cell: the paper's simulated evaluation.

Every model is evaluated on its own cell built from the same config and seed, so all models see the same
first scene and the same sequence of scene draws; each then clears the bin in the paper's epochs (until the
graspable area is empty or after five failures in a row), 16 deployment angles, argmax.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from grasping.episode import run_epoch
from grasping.geometry import AngleGrid
from grasping.learning.persist import load_model
from grasping.policy import GraspPolicy
from grasping.stats import wilson_interval

_MAX_EMPTY_EPOCHS = 3


@dataclass
class ModelScore:
    """Outcome of a model's simulated picks."""

    name: str
    attempts: int
    successes: int
    epochs: int
    episodes: list[Path] = field(default_factory=list)
    """Rerun recordings of the first epochs."""
    proxy_probs: list[float] = field(default_factory=list)
    """The affordance proxy's success probability for every executed pick (when a proxy was given)."""
    outcomes: list[bool] = field(default_factory=list)
    """Success of every executed pick, in pick order."""

    @property
    def rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.attempts)


@dataclass(frozen=True)
class _Job:
    name: str
    model_path: Path
    sim: Any
    seed: int
    picks: int
    n_angles: int
    n_angles_deploy: int
    record_episodes: int
    record_dir: Path
    proxy_path: Path | None = None


def proxy_agreement(scores: Iterable[ModelScore]) -> dict[str, float]:
    """How well the proxy's verdicts (probability > 0.5) match the simulated outcomes of the same picks:
    balanced accuracy and accuracy over every pick of ``scores``, and the picks counted."""
    from grasping.learning.proxy import balanced_accuracy_from

    probs = np.array([p for s in scores for p in s.proxy_probs], dtype=np.float64)
    actual = np.array([o for s in scores for o in s.outcomes if s.proxy_probs], dtype=np.float64)
    if not len(probs):
        return {"proxy_picks": 0}
    return {
        "proxy_balanced_accuracy": balanced_accuracy_from(probs, actual),
        "proxy_accuracy": float(((probs > 0.5) == (actual > 0.5)).mean()),
        "proxy_mean_prob": float(probs.mean()),
        "proxy_picks": len(probs),
    }


def evaluate_models(
    *,
    model_paths: Mapping[str, Path],
    scale: Any,
    seed: int,
    picks: int,
    record_episodes: int,
    record_dir: Path,
    map_fn: Callable[[Callable[[_Job], ModelScore], Iterable[_Job]], list[ModelScore]] | None = None,
    proxy_path: Path | None = None,
) -> dict[str, ModelScore]:
    """``picks`` simulated picks for every model in ``model_paths`` (name -> model file), in parallel
    through ``map_fn`` (a ctx's ``map``) when given. ``scale`` is a ``grasping.presets.Scale``. With
    ``proxy_path`` (an affordance model) every executed pick is also scored by the proxy."""
    jobs = [
        _Job(name=name, model_path=Path(path), sim=scale.sim, seed=seed, picks=picks, n_angles=scale.n_angles,
             n_angles_deploy=scale.n_angles_deploy, record_episodes=record_episodes, record_dir=record_dir,
             proxy_path=None if proxy_path is None else Path(proxy_path))
        for name, path in model_paths.items()
    ]
    results = (map_fn or (lambda fn, items: [fn(i) for i in items]))(_evaluate, jobs)
    return {score.name: score for score in results}


def _evaluate(job: _Job) -> ModelScore:
    # imported here: only the simulated evaluation needs pybullet and rerun
    from grasping.sim.cell import SimCell
    from grasping.viz import EpisodeRecorder

    model = load_model(job.model_path)
    proxy = None if job.proxy_path is None else load_model(job.proxy_path).eval()
    score = ModelScore(name=job.name, attempts=0, successes=0, epochs=0)
    empty_epochs = 0
    with SimCell(job.sim, seed=job.seed) as cell:
        policy = GraspPolicy(model, workspace=cell.workspace, n_angles_deploy=job.n_angles_deploy,
                             n_angles_model=job.n_angles)
        while score.attempts < job.picks:
            recorder = None
            if score.epochs < job.record_episodes:
                job.record_dir.mkdir(parents=True, exist_ok=True)
                path = job.record_dir / f"{job.name}-epoch{score.epochs:03d}.rrd"
                recorder = EpisodeRecorder(path, workspace=cell.workspace, name=f"{job.name} epoch {score.epochs}")
                score.episodes.append(path)
            picked = [0]

            def on_pick(obs, grasp, outcome, recorder=recorder, picked=picked) -> None:  # noqa: ANN001
                score.outcomes.append(bool(outcome.success))
                if proxy is not None:
                    score.proxy_probs.append(proxy_probability(proxy, obs.depth_m, grasp, n_angles=job.n_angles))
                if recorder is not None:
                    recorder.log_pick(index=picked[0], obs=obs, grasp=grasp, outcome=outcome,
                                      affordance=policy.scores(obs.depth_m)[grasp.angle_index],
                                      scene=obs.info.get("scene"))  # the scene the images show, before the pick
                picked[0] += 1

            try:
                outcomes = run_epoch(cell, policy, max_picks=job.picks - score.attempts, on_pick=on_pick)
            finally:
                if recorder is not None:
                    recorder.close()
            score.epochs += 1
            score.attempts += len(outcomes)
            score.successes += sum(1 for o in outcomes if o.success)
            empty_epochs = 0 if outcomes else empty_epochs + 1
            if empty_epochs >= _MAX_EMPTY_EPOCHS:
                raise RuntimeError(f"evaluate {job.name}: {_MAX_EMPTY_EPOCHS} scenes in a row were empty at the start")
    return score


def proxy_probability(proxy: Any, depth_m: np.ndarray, grasp: Any, *, n_angles: int) -> float:
    """The affordance proxy's sigmoid at ``grasp`` (its angle rescaled to the proxy's ``n_angles`` grid)."""
    if n_angles % grasp.n_angles:
        raise ValueError(f"proxy_probability: a {grasp.n_angles}-angle grasp does not lie on the {n_angles} grid")
    k = AngleGrid(n_angles).rescale_from(grasp.angle_index, grasp.n_angles)
    with torch.inference_mode():
        depth = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None, None]
        logits = proxy(depth, torch.tensor([[k]], dtype=torch.int64), n_angles)
    return float(torch.sigmoid(logits[0, 0, grasp.row, grasp.col]))
