"""The evaluation steps: a bank of bin states, and models judged by simulated picks (``grasping.sim_eval``).

``grasping.studies`` re-exports them, so a study file names them ``grasping.studies:bank_states`` and
``grasping.studies:evaluate_in_sim`` like every other step. Their parameters carry their ranges in their
signatures; what else ``evaluate_in_sim`` would refuse (combinations of parameters, the models of its
upstream stages) is found when the study file loads by ``grasping.evaluation_check``, which also names
the models an evaluation judges.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from grasping.context import StepContext
from grasping.eval_ledger import EPISODE_LEDGER, JobLedger
from grasping.evaluation import EvalSetup
from grasping.evaluation_check import REGISTERED_PREFIX, model_label, registered_label
from grasping.inference import BatchScorer
from grasping.learning.persist import read_model_file
from grasping.policy import deploy_chunk
from grasping.presets import SCALES as SCALES, Scale  # SCALES: the scales its steps run at
from grasping.sim.bank import (
    BANK_FILE,
    BANK_LABELLERS,
    BankState,
    collect_episode,
    number_states,
    read_bank,
    sim_fingerprint,
    write_bank,
)
from grasping.sim_eval import (
    PROXY_PROTOCOLS,
    PROXY_STATISTICS,
    evaluation_problem,
    report_evaluation,
    run_bank,
    run_episodes,
)
from grasping.step_base import MODEL_FILE, Count, begin as _begin, derived_seed as _seed, inputs, reads

BankLabeller = Literal[BANK_LABELLERS]  # type: ignore[valid-type] - the bank's labellers, as a signature's type
"""The scripted labellers a bank may be collected with."""


@inputs()
@reads("sim", "n_angles")
def bank_states(
    ctx: StepContext, *, n_states: Count = 1000, stride: Count = 3, labeller: BankLabeller = "human"
) -> dict[str, Any]:
    """A bank of ``n_states`` bin states (``grasping.sim.bank``) for paired evaluation: the states before
    every ``stride``-th pick of the scripted ``labeller``'s bin-clearing episodes, collected on the
    trial's pool (``ctx.map``); the same bank for any number of actors."""
    scale = _begin(ctx)
    seed = _seed(ctx, 60)
    episodes: list[list[BankState]] = []
    per_episode = max(1.0, 0.5 * scale.sim.n_blocks / stride)
    while sum(map(len, episodes)) < n_states:
        have = sum(map(len, episodes))
        if episodes:
            per_episode = max(1.0, have / len(episodes))
        n = max(1, math.ceil((n_states - have) / per_episode), 0 if episodes else int(ctx.cpus))
        jobs = [(scale.sim, seed, e, stride, labeller) for e in range(len(episodes), len(episodes) + n)]
        episodes += ctx.map(_bank_episode, jobs)
    states = number_states(episodes, n_states)
    path = write_bank(ctx.workdir / BANK_FILE, states, config=scale.sim, seed=seed, labeller=labeller)
    ctx.log_artifact(path)
    blocks = [len(s.blocks) for s in states]
    result = {
        "n_states": len(states),
        "episodes": len({s.episode for s in states}),
        "full_bins": sum(1 for s in states if s.pick == 0),
        "mean_blocks": float(np.mean(blocks)),
        "min_blocks": int(min(blocks)),
        "max_blocks": int(max(blocks)),
        "sim_fingerprint": sim_fingerprint(scale.sim),
    }
    ctx.log_metrics({k: float(v) for k, v in result.items() if not isinstance(v, str)})
    return result


def _bank_episode(job: tuple[Any, int, int, int, str]) -> list[BankState]:
    config, seed, episode, stride, labeller = job
    return collect_episode(config=config, seed=seed, episode=episode, stride=stride, labeller=labeller)


@reads("sim", "n_angles", "n_angles_deploy")
def evaluate_in_sim(
    ctx: StepContext,
    *,
    mode: str = "episodes",
    picks: int | None = None,
    models: tuple[str, ...] = ("teacher", "student"),
    record_episodes: int = 1,
    score_with_proxy: bool = False,
    bank: str = "bank",
    inference: str = "local",
    pairs: list[list[str]] | None = None,
    proxy_protocols: Sequence[str] = tuple(PROXY_PROTOCOLS),
    proxy_statistics: Sequence[str] = tuple(PROXY_STATISTICS),
) -> dict[str, Any]:
    """Judge each upstream model by picks in the pybullet cell, sharded over the trial's pool of actors
    (``ctx.map``: one per CPU of the trial, or the stage's ``resources.actors``).

    ``mode="episodes"``: the paper's protocol, ``picks`` per model (required) over the same episodes
    (bin clearing until empty or five failures in a row, 16 angles, argmax); Wilson and episode-bootstrap
    intervals. ``mode="bank"``: every model picks once from each state of the ``bank`` stage's bank (its
    first ``picks`` states when given); per-model rates and, for every pair of models, the paired
    difference, its intervals, exact McNemar and the smallest detectable difference.
    ``score_with_proxy`` (needs the ``proxy`` stage) also asks the affordance proxy about every pick.
    ``pairs``: the pairs ``[first, second]`` of model names whose paired difference (first - second) is
    reported, e.g. ``[student:label_fraction:0.1, teacher:label_fraction:1]`` for the 10-fold claim;
    default every pair, later model first. Each pair also gets the proxy's difference of the same two models
    on the validation scenes (from their training results) under each of ``proxy_protocols`` (``human``: at
    the human angle; ``teacher``: a student at its teacher's angles, the paper's protocol) and
    ``proxy_statistics`` (``last`` epoch, or the paper's ``ema``): the secondary judge beside the primary.
    ``inference="served"``: the actors send their heightmaps to one batching inference service on the
    trial's GPUs (``ctx.serve``) instead of each running the models (``"local"``); the same grasps.
    Every pick is logged as a row of ``outcomes.parquet``."""
    scale = _begin(ctx)
    problem = evaluation_problem(
        mode=mode,
        picks=picks,
        models=models,
        record_episodes=record_episodes,
        inference=inference,
        proxy_protocols=proxy_protocols,
        proxy_statistics=proxy_statistics,
    )
    if problem:
        raise ValueError(f"evaluate_in_sim {problem[0]}: {problem[1]}")
    model_bytes, trained = {}, {}
    for name, up in _models(ctx, models).items():
        trained[name] = up.result
        path = up.artifact(MODEL_FILE)
        meta = read_model_file(path).get("meta", {})
        if meta.get("scale", scale.name) != scale.name:
            raise ValueError(
                f"evaluate_in_sim models: {name!r} was trained at scale {meta.get('scale')!r}; "
                f"this evaluation runs at {scale.name!r}"
            )
        model_bytes[name] = path.read_bytes()
    proxy = ctx.upstream("proxy").artifact(MODEL_FILE).read_bytes() if score_with_proxy else None
    states = _banked_states(ctx, bank=bank, scale=scale, picks=picks) if mode == "bank" else None
    # One thread per actor: every pool actor holds one CPU (the in-process case runs on one as well).
    setup = EvalSetup(
        sim=scale.sim,
        seed=_seed(ctx, 50),
        n_angles=scale.n_angles,
        n_angles_deploy=scale.n_angles_deploy,
        models=model_bytes,
        proxy=proxy,
        threads=1,
        chunk_size=deploy_chunk(device="cpu", image_px=scale.sim.image_px),
    )
    judge = functools.partial(
        _evaluate,
        ctx,
        mode=mode,
        picks=picks,
        states=states,
        record_episodes=record_episodes,
        score_with_proxy=score_with_proxy,
        pairs=pairs,
        trained=trained,
        proxy=(proxy_protocols, proxy_statistics),
    )
    if inference == "served":
        factory = functools.partial(
            BatchScorer,
            models=model_bytes,
            workspace=scale.sim.workspace,
            n_angles=scale.n_angles,
            n_angles_deploy=scale.n_angles_deploy,
        )
        with ctx.serve(factory) as served:
            # the actors keep only the models' names: the service holds the networks
            setup = dataclasses.replace(setup, served=served, models={name: b"" for name in model_bytes})
            return judge(setup)
    return judge(setup)


def _models(ctx: StepContext, models: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """Model name -> the upstream trial holding it: a needed stage is one model named by the stage; a
    gathered stage gives one model per trial, named by its grid values (``teacher:label_fraction:0.1``);
    a registered model ``models:/NAME@ALIAS`` is the trial its alias names, named ``NAME:ALIAS``."""
    out: dict[str, Any] = {}
    for i, stage in enumerate(models):
        if stage.startswith(REGISTERED_PREFIX):
            up = ctx.registered_model(stage, field=f"evaluate_in_sim models[{i}]")
            out[registered_label(stage)] = up
            continue
        try:
            out[stage] = ctx.upstream(stage)
            continue
        except KeyError:
            pass
        for up in ctx.gathered(stage):
            out[model_label(stage, up.name)] = up
    return out


def _banked_states(ctx: StepContext, *, bank: str, scale: Scale, picks: int | None) -> list[BankState]:
    """The bank stage's states (its first ``picks``), refused when built in another cell than this scale's."""
    stored = read_bank(ctx.upstream(bank).artifact(BANK_FILE))
    if stored.sim_fingerprint != sim_fingerprint(scale.sim):
        raise ValueError(
            f"evaluate_in_sim bank: the bank of stage {bank!r} ({stored.path}) was built in another "
            f"cell (sim config {stored.sim_fingerprint}) than this {scale.name!r} evaluation's "
            f"({sim_fingerprint(scale.sim)})"
        )
    return list(stored.states[: picks or len(stored.states)])


def _evaluate(
    ctx: StepContext,
    setup: EvalSetup,
    *,
    mode: str,
    picks: int | None,
    states: list[BankState] | None,
    record_episodes: int,
    score_with_proxy: bool,
    pairs: list[list[str]] | None,
    trained: dict[str, Any],
    proxy: tuple[Sequence[str], Sequence[str]],
) -> dict[str, Any]:
    started = time.perf_counter()
    per_model = int(picks) if mode == "episodes" else len(states or [])
    # Each finished job's picks count towards the trial's progress while the pool still works; an
    # episodic evaluation also keeps each finished job, so that a restarted trial resumes (the bank's
    # jobs are minutes, episodes an hour and more).
    ledger = JobLedger(ctx.checkpoint_dir / EPISODE_LEDGER) if mode == "episodes" else None
    completed = ledger.load() if ledger is not None else {}
    meter = PickMeter(ctx, total=per_model * len(setup.models), done=sum(len(r.records) for r in completed.values()))

    def kept_and_counted(job: Any, result: Any) -> None:
        ledger.append(job, result)  # type: ignore[union-attr] - only wired in episodes mode
        meter(job, result)

    map_fn = functools.partial(ctx.map, on_done=meter if ledger is None else kept_and_counted)
    if mode == "episodes":
        by_model, recordings, jobs = run_episodes(
            setup=setup, picks=int(picks), map_fn=map_fn, record_episodes=record_episodes, completed=completed
        )
        for (name, episode), blob in sorted(recordings.items()):
            path = ctx.workdir / "episodes" / f"{name}-episode{episode:03d}.rrd"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(blob)
            ctx.log_episode(path)
    else:
        by_model, jobs = run_bank(setup=setup, states=states or [], map_fn=map_fn)
    wall = time.perf_counter() - started
    return report_evaluation(
        ctx,
        mode=mode,
        by_model=by_model,
        jobs=jobs,
        wall_s=wall,
        score_with_proxy=score_with_proxy,
        compare=None if pairs is None else [(str(a), str(b)) for a, b in pairs],
        trained=trained,
        proxy_protocols=proxy[0],
        proxy_statistics=proxy[1],
    )


class PickMeter:
    """The picks done of all the models' ``total``, reported as the trial's progress (``on_done`` of its map)."""

    def __init__(self, ctx: StepContext, *, total: int, done: int = 0) -> None:
        self._ctx, self.total, self.done = ctx, total, min(total, done)
        ctx.report_progress(done=self.done, total=total, unit="picks")

    def __call__(self, _job: Any, result: Any) -> None:
        # an episode may end past the picks asked of its model: those are not counted in the result either
        self.done = min(self.total, self.done + len(result.records))
        self._ctx.report_progress(done=self.done, total=self.total, unit="picks")
