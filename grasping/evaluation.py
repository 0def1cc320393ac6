"""Judging grasp networks by picks in the pybullet cell: the work one evaluation actor does.

Two designs, both sharded so that the result never depends on how many actors ran it or in what order:

* ``episodes`` (the paper's protocol): episode ``e`` is scene ``e`` of the evaluation seed, cleared by
  the model until 98% of the graspable area is background or five failures in a row, 16 angles, argmax.
  Every model runs the same episodes; a model's N picks are the first N of its episodes in order.
* ``bank``: every model picks once from every banked bin state (``grasping.sim.bank``); outcomes pair by
  state, which is what lets a few thousand picks tell two models apart.

An ``EvalWorker`` is what a pool actor runs: it holds the models as bytes (so an actor on any node can
load them), builds one cell and one policy per model the first time it needs them, and turns each job
(one episode, or one shard of bank states) into ``PickRecord`` rows; both pick through
``grasping.episode.pick_epoch``, the loop the real evaluation runs too (a bank state is an epoch stopped
after its first pick). Nothing here knows about the pool.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from grasping.episode import pick_epoch, run_epoch
from grasping.geometry import AngleGrid
from grasping.sim.bank import BankState
from grasping.sim.config import SimConfig

MODES = ("episodes", "bank")
EPISODE_PICK_CAP = 4
"""An episode is cut after this many picks per block of the scene (a model may fail and succeed forever)."""


@dataclass(frozen=True)
class PickRecord:
    """One executed pick of one model: a row of the evaluation's outcomes table."""

    model: str
    mode: str
    """``episodes`` or ``bank``."""
    unit: int
    """The episode index (episodes) or the bank state index (bank): what picks pair or cluster by."""
    cluster: int
    """Picks that share a bin: the episode (episodes) or the labeller episode the state came from (bank)."""
    pick: int
    """Pick number within the episode (0 for a bank state)."""
    row: int
    col: int
    angle_index: int
    n_angles: int
    score: float
    success: bool
    proxy_prob: float
    """The affordance proxy's success probability for this grasp (NaN when not asked)."""
    policy_s: float
    """Wall seconds the policy took to choose the grasp."""
    sim_s: float
    """Wall seconds the cell took: observing, picking and (amortised on the first pick) resetting."""


@dataclass(frozen=True)
class EvalSetup:
    """What every actor of one evaluation needs; sent to the pool once."""

    sim: SimConfig
    seed: int
    """Episode ``e`` is scene ``e`` of this seed."""
    n_angles: int
    """The models' training grid."""
    n_angles_deploy: int
    models: Mapping[str, bytes]
    """Model files' bytes, by name."""
    proxy: bytes | None = None
    """The affordance proxy's model file, when every pick is also to be scored by it."""
    threads: int = 1
    """torch threads per actor (its CPUs)."""
    chunk_size: int | None = None
    """Deployed angles per backbone call (None: all in one; see ``grasping.policy.deploy_chunk``)."""
    served: Any = None
    """An inference service (``StepContext.serve`` of a ``grasping.inference.BatchScorer``): the actors
    send it their heightmaps instead of running the models themselves."""


@dataclass(frozen=True)
class EpisodeJob:
    model: str
    episode: int
    record: bool = False
    """Also write a rerun recording of the episode (returned as bytes)."""


@dataclass(frozen=True)
class BankJob:
    model: str
    states: tuple[BankState, ...]


@dataclass
class JobResult:
    records: list[PickRecord]
    recording: bytes | None = None
    cpu_s: float = 0.0
    """CPU seconds the actor's process spent on this job."""
    pid: int = 0
    peak_rss_mb: float = 0.0
    """The actor process's peak resident memory so far (shared library pages included)."""
    pss_mb: float = float("nan")
    """Its proportional set size after the job: shared pages divided among the processes that map them."""


def _pss_mb() -> float:
    try:
        with open("/proc/self/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024
    except OSError:  # not Linux
        pass
    return float("nan")


def _load_bytes(blob: bytes) -> torch.nn.Module:
    from grasping.learning.persist import load_model

    with tempfile.TemporaryDirectory(prefix="eval-model-") as tmp:
        path = Path(tmp) / "model.pt"
        path.write_bytes(blob)
        return load_model(path)


def proxy_probability(proxy: Any, depth_m: np.ndarray, grasp: Any, *, n_angles: int) -> float:
    """The affordance proxy's sigmoid at ``grasp`` (its angle rescaled to the proxy's ``n_angles`` grid)."""
    if n_angles % grasp.n_angles:
        raise ValueError(f"proxy_probability: a {grasp.n_angles}-angle grasp does not lie on the {n_angles} grid")
    k = AngleGrid(n_angles).rescale_from(grasp.angle_index, grasp.n_angles)
    with torch.inference_mode():
        depth = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None, None]
        logits = proxy(depth, torch.tensor([[k]], dtype=torch.int64), n_angles)
    return float(torch.sigmoid(logits[0, 0, grasp.row, grasp.col]))


class _TimedPolicy:
    """A policy that keeps how long its last call took (what a pick's ``policy_s`` is)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.last_s = 0.0

    def __call__(self, obs: Any) -> Any:
        t0 = time.perf_counter()
        grasp = self.policy(obs)
        self.last_s = time.perf_counter() - t0
        return grasp


class EvalWorker:
    """A pool actor's work function: ``worker(job) -> JobResult`` for episode and bank jobs."""

    def __init__(self, setup: EvalSetup) -> None:
        self.setup = setup
        self._cell: Any = None
        self._policies: dict[str, Any] = {}
        self._proxy: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {"setup": self.setup}  # the cell and the loaded models are per process

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["setup"])

    def _ready(self, model: str) -> tuple[Any, Any]:
        from grasping.policy import GraspPolicy
        from grasping.sim.cell import SimCell

        if self._cell is None:
            torch.set_num_threads(max(1, int(self.setup.threads)))
            self._cell = SimCell(self.setup.sim, seed=self.setup.seed).open()
            if self.setup.proxy is not None:
                self._proxy = _load_bytes(self.setup.proxy).eval()
        if model not in self._policies:
            if model not in self.setup.models:
                raise ValueError(
                    f"evaluation job names model {model!r}; this evaluation has {sorted(self.setup.models)}"
                )
            if self.setup.served is not None:
                from grasping.inference import RemotePolicy

                self._policies[model] = RemotePolicy(self.setup.served, model=model, workspace=self._cell.workspace)
                return self._cell, self._policies[model]
            self._policies[model] = GraspPolicy(
                _load_bytes(self.setup.models[model]),
                workspace=self._cell.workspace,
                n_angles_deploy=self.setup.n_angles_deploy,
                n_angles_model=self.setup.n_angles,
                chunk_size=self.setup.chunk_size,
            )
        return self._cell, self._policies[model]

    def __call__(self, job: EpisodeJob | BankJob) -> JobResult:
        cpu0 = time.process_time()
        if isinstance(job, EpisodeJob):
            out = self._episode(job)
        elif isinstance(job, BankJob):
            out = self._bank(job)
        else:
            raise TypeError(f"EvalWorker: unknown job {type(job).__name__}")
        out.cpu_s = time.process_time() - cpu0
        out.pid = os.getpid()
        out.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out.pss_mb = _pss_mb()
        return out

    def _record(
        self,
        *,
        model: str,
        mode: str,
        unit: int,
        cluster: int,
        pick: int,
        obs: Any,
        grasp: Any,
        success: bool,
        policy_s: float,
        sim_s: float,
    ) -> PickRecord:
        prob = float("nan")
        if self._proxy is not None:
            prob = proxy_probability(self._proxy, obs.depth_m, grasp, n_angles=self.setup.n_angles)
        return PickRecord(
            model=model,
            mode=mode,
            unit=unit,
            cluster=cluster,
            pick=pick,
            row=int(grasp.row),
            col=int(grasp.col),
            angle_index=int(grasp.angle_index),
            n_angles=int(grasp.n_angles),
            score=float(grasp.score if grasp.score is not None else float("nan")),
            success=bool(success),
            proxy_prob=prob,
            policy_s=policy_s,
            sim_s=sim_s,
        )

    def _episode(self, job: EpisodeJob) -> JobResult:
        from grasping.viz import EpisodeRecorder

        cell, policy = self._ready(job.model)
        t = time.perf_counter()
        cell.reset_scene(job.episode)
        reset_s = [time.perf_counter() - t]  # the reset is charged to the episode's first pick
        records: list[PickRecord] = []
        timed = _TimedPolicy(policy)

        recorder, tmp = None, None
        if job.record:
            tmp = tempfile.TemporaryDirectory(prefix="eval-rrd-")
            recorder = EpisodeRecorder(
                Path(tmp.name) / "episode.rrd", workspace=cell.workspace, name=f"{job.model} episode {job.episode}"
            )
        last = [time.perf_counter()]

        def on_pick(obs, grasp, outcome) -> None:  # noqa: ANN001
            now = time.perf_counter()
            sim_s = now - last[0] - timed.last_s + (reset_s.pop() if reset_s else 0.0)
            records.append(
                self._record(
                    model=job.model,
                    mode="episodes",
                    unit=job.episode,
                    cluster=job.episode,
                    pick=len(records),
                    obs=obs,
                    grasp=grasp,
                    success=outcome.success,
                    policy_s=timed.last_s,
                    sim_s=max(0.0, sim_s),
                )
            )
            if recorder is not None:
                maps = getattr(policy, "scores", None)  # a remote policy has no local maps to show
                recorder.log_pick(
                    index=len(records) - 1,
                    obs=obs,
                    grasp=grasp,
                    outcome=outcome,
                    affordance=None if maps is None else maps(obs.depth_m)[grasp.angle_index],
                    scene=obs.info.get("scene"),
                )
            last[0] = time.perf_counter()

        try:
            run_epoch(cell, timed, max_picks=EPISODE_PICK_CAP * self.setup.sim.n_blocks, on_pick=on_pick)
            recording = None
            if recorder is not None:
                recorder.close()
                recording = recorder.path.read_bytes()
        finally:
            if tmp is not None:
                tmp.cleanup()
        return JobResult(records=records, recording=recording)

    def _bank(self, job: BankJob) -> JobResult:
        cell, policy = self._ready(job.model)
        timed = _TimedPolicy(policy)
        records = []
        for state in job.states:
            t0 = time.perf_counter()
            cell.restore(state.blocks, scene_index=state.index)

            def on_pick(obs, grasp, outcome, state: BankState = state, t0: float = t0) -> None:  # noqa: ANN001
                sim_s = time.perf_counter() - t0 - timed.last_s
                records.append(
                    self._record(
                        model=job.model,
                        mode="bank",
                        unit=state.index,
                        cluster=state.episode,
                        pick=0,
                        obs=obs,
                        grasp=grasp,
                        success=outcome.success,
                        policy_s=timed.last_s,
                        sim_s=sim_s,
                    )
                )

            # one pick per state: the epoch's loop, stopped after its first pick
            run = pick_epoch(cell, timed, stop=lambda made: "picked" if made else None, on_pick=on_pick)
            if run.end == "empty":
                raise ValueError(f"bank state {state.index} is an empty bin; a bank holds only bins to pick from")
        return JobResult(records=records)
