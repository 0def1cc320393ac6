"""The picking protocol shared by the simulated and the real cell (the paper's epochs).

An epoch picks from the current scene until its graspable area is empty (at least 98% of the pixels at
background depth) or after five failures in a row; then the scene is reset for the next epoch. The
functions here only talk to a ``Cell`` and a ``Policy``, so an evaluation cannot tell sim from real.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from grasping.cell import Cell
from grasping.types import Attempt, Grasp, Observation, PickOutcome, Policy

LABELLERS = ("human", "robot")
_MAX_EMPTY_EPOCHS = 3


def is_empty(obs: Observation, *, background_tol_m: float = 0.002, empty_fraction: float = 0.98) -> bool:
    """True when at least ``empty_fraction`` of the graspable area lies within ``background_tol_m`` of the table."""
    if not (math.isfinite(background_tol_m) and background_tol_m >= 0):
        raise ValueError(f"is_empty background_tol_m={background_tol_m!r}: must be a finite number >= 0")
    if not 0.0 < empty_fraction <= 1.0:
        raise ValueError(f"is_empty empty_fraction={empty_fraction!r}: must be in (0, 1]")
    depth = np.asarray(obs.depth_m)
    n = obs.workspace.size_px
    if depth.shape != (n, n):
        raise ValueError(f"is_empty: depth_m has shape {depth.shape}; the workspace needs ({n}, {n})")
    region = depth[obs.workspace.graspable_mask()]
    if not np.all(np.isfinite(region)):
        raise ValueError("is_empty: depth_m has non-finite values in the graspable area")
    return float(np.mean(region <= background_tol_m)) >= empty_fraction


def run_epoch(
    cell: Cell,
    policy: Policy,
    *,
    max_consecutive_failures: int = 5,
    max_picks: int | None = None,
    on_pick: Callable[[Observation, Grasp, PickOutcome], None] | None = None,
) -> list[PickOutcome]:
    """Pick from the cell's current scene until it is empty or ``max_consecutive_failures`` in a row.

    The scene is then reset, so the next epoch starts on a fresh one. With ``max_picks`` the epoch may
    stop early; it is then left as it is (not reset), and the last outcome's ``info['epoch_end']`` says
    ``max_picks``. Otherwise ``epoch_end`` is ``empty`` or ``failures`` (absent when no pick was made).
    """
    if isinstance(max_consecutive_failures, bool) or not isinstance(max_consecutive_failures, int) \
            or max_consecutive_failures < 1:
        raise ValueError(f"run_epoch max_consecutive_failures={max_consecutive_failures!r}: must be an integer >= 1")
    if max_picks is not None and (isinstance(max_picks, bool) or not isinstance(max_picks, int) or max_picks < 0):
        raise ValueError(f"run_epoch max_picks={max_picks!r}: must be None or an integer >= 0")
    outcomes: list[PickOutcome] = []
    failures = 0
    end = "empty"
    while True:
        if max_picks is not None and len(outcomes) >= max_picks:
            end = "max_picks"
            break
        obs = cell.observe()
        if is_empty(obs):
            end = "empty"
            break
        grasp = policy(obs)
        outcome = cell.pick(grasp)
        outcomes.append(outcome)
        if on_pick is not None:
            on_pick(obs, grasp, outcome)
        failures = 0 if outcome.success else failures + 1
        if failures >= max_consecutive_failures:
            end = "failures"
            break
    if outcomes:
        outcomes[-1].info["epoch_end"] = end
    if end != "max_picks":
        cell.reset_scene()
    return outcomes


def episode_id(scene_id: str) -> str:
    """The epoch a collected scene id belongs to (``collect_attempts`` names scenes ``<epoch>-p<pick>``)."""
    return scene_id.rsplit("-p", 1)[0]


def collect_attempts(
    *,
    config: object,
    seed: int,
    n_attempts: int,
    labeller: str,
    n_angles: int = 64,
    scene_prefix: str = "",
) -> list[Attempt]:
    """Collect ``n_attempts`` grasp attempts in a simulated cell with the named labeller.

    ``labeller`` is ``human`` (the human-like oracle, source ``human``) or ``robot`` (the exploring
    policy, source ``robot``). Each attempt keeps the pre-pick depth and RGB; its ``scene_id`` names the
    seed, epoch and pick, so every observation has its own id.
    """
    # imported here: the protocol above is shared with the real cell, which must not need pybullet
    from grasping.sim.cell import SimCell
    from grasping.sim.labellers import ExploringPolicy, HumanLikeOracle

    if labeller not in LABELLERS:
        raise ValueError(f"collect_attempts labeller={labeller!r}: allowed: {LABELLERS}")
    if isinstance(n_attempts, bool) or not isinstance(n_attempts, int) or n_attempts < 0:
        raise ValueError(f"collect_attempts n_attempts={n_attempts!r}: must be an integer >= 0")
    attempts: list[Attempt] = []
    rng = np.random.default_rng([seed, 7919])  # the labeller's own stream, apart from the scenes'
    with SimCell(config, seed=seed) as cell:
        if labeller == "human":
            policy: Policy = HumanLikeOracle(cell, rng=rng, n_angles=n_angles)
        else:
            policy = ExploringPolicy(cell, rng=rng, n_angles=n_angles)
        source = labeller
        empty_epochs = 0
        while len(attempts) < n_attempts:
            epoch = cell.world.scene_index

            def record(obs: Observation, grasp: Grasp, outcome: PickOutcome, epoch: int = epoch) -> None:
                attempts.append(
                    Attempt(
                        scene_id=f"{scene_prefix}s{seed}-e{epoch}-p{obs.info['pick_index']}",
                        depth_m=obs.depth_m,
                        row=grasp.row,
                        col=grasp.col,
                        angle_index=grasp.angle_index,
                        n_angles=grasp.n_angles,
                        success=bool(outcome.success),
                        source=source,
                        rgb=obs.rgb,
                    )
                )

            done = run_epoch(cell, policy, max_picks=n_attempts - len(attempts), on_pick=record)
            empty_epochs = 0 if done else empty_epochs + 1
            if empty_epochs >= _MAX_EMPTY_EPOCHS:
                raise RuntimeError(
                    f"collect_attempts: {_MAX_EMPTY_EPOCHS} scenes in a row were empty at the start; "
                    "check SimConfig.n_blocks and drop_spread_m"
                )
    return attempts
