"""The picking protocol shared by the simulated and the real cell (the paper's epochs): the one pick loop.

An epoch picks from the current scene until its graspable area is empty (at least 98% of the pixels at
background depth) or after five failures in a row. ``pick_epoch`` is that loop, for every caller: the sim
evaluation, the labellers and the bank (through ``run_epoch``, which then resets the scene) and the
resumable real evaluation (which resets before an epoch, resumes a half-done one from its ledger and asks
its slot before every observation). What differs is passed in: a ``stop`` hook, the failures an epoch
resumes with, what to do with each pick. ``check_scenes_come_full`` is the one guard against a reset that
leaves the scene empty. The loop only talks to a ``Cell`` and a ``Policy``, so an evaluation cannot tell
sim from real. ``collect_attempts`` is the data collection on top of it: a scripted labeller's picks in a
pybullet cell (imported when called, so the real cell never needs pybullet), each scene id naming its
epoch (``episode_id``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from grasping.cell import Cell
from grasping.types import Attempt, Grasp, Observation, PickOutcome, Policy

LABELLERS = ("human", "robot")
MAX_EMPTY_EPOCHS = 3
"""Epochs in a row that found their fresh scene empty before a loop gives up on the cell's reset."""
EVALUATION_ROLE = "evaluation"
"""The ``role`` an evaluation by picks (simulated or real) declares in its result, for readers of runs."""
EPOCH_ENDS = ("empty", "failures")
"""Why an epoch ends by itself; a ``stop`` hook may end one early with a reason of its own."""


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


@dataclass
class EpochRun:
    """What one call of ``pick_epoch`` did: its picks in order and why it ended."""

    outcomes: list[PickOutcome]
    end: str
    """``empty`` or ``failures`` (the epoch is over), or the reason the ``stop`` hook gave (it is not)."""


def _check_failures(max_consecutive_failures: int, who: str) -> None:
    if (
        isinstance(max_consecutive_failures, bool)
        or not isinstance(max_consecutive_failures, int)
        or max_consecutive_failures < 1
    ):
        raise ValueError(f"{who} max_consecutive_failures={max_consecutive_failures!r}: must be an integer >= 1")


def pick_epoch(
    cell: Cell,
    policy: Policy,
    *,
    max_consecutive_failures: int = 5,
    failures: int = 0,
    stop: Callable[[int], str | None] | None = None,
    on_pick: Callable[[Observation, Grasp, PickOutcome], None] | None = None,
) -> EpochRun:
    """Pick from the cell's current scene until it is empty, ``max_consecutive_failures`` in a row, or
    ``stop`` says why not to go on.

    ``stop(picks_made)`` is asked before every observation; a reason (not None) ends the call there, the
    scene left as it is. ``failures``: the failures in a row the epoch already had (a resumed epoch).
    ``on_pick(obs, grasp, outcome)`` sees every pick once it was measured. The scene is never reset here.
    """
    _check_failures(max_consecutive_failures, "pick_epoch")
    outcomes: list[PickOutcome] = []
    while True:
        reason = stop(len(outcomes)) if stop is not None else None
        if reason is not None:
            return EpochRun(outcomes, reason)
        obs = cell.observe()
        if not obs.depth_m.flags.writeable:  # arrays shipped from the hardware actor arrive read-only
            obs.depth_m = obs.depth_m.copy()
        if is_empty(obs):
            return EpochRun(outcomes, "empty")
        grasp = policy(obs)
        outcome = cell.pick(grasp)
        outcomes.append(outcome)
        if on_pick is not None:
            on_pick(obs, grasp, outcome)
        failures = 0 if outcome.success else failures + 1
        if failures >= max_consecutive_failures:
            return EpochRun(outcomes, "failures")


def run_epoch(
    cell: Cell,
    policy: Policy,
    *,
    max_consecutive_failures: int = 5,
    max_picks: int | None = None,
    on_pick: Callable[[Observation, Grasp, PickOutcome], None] | None = None,
) -> list[PickOutcome]:
    """One whole epoch of ``pick_epoch`` on the cell's current scene; then the scene is reset, so the next
    epoch starts on a fresh one.

    With ``max_picks`` the epoch may stop early; it is then left as it is (not reset), and the last
    outcome's ``info['epoch_end']`` says ``max_picks``. Otherwise ``epoch_end`` is ``empty`` or
    ``failures`` (absent when no pick was made).
    """
    _check_failures(max_consecutive_failures, "run_epoch")
    if max_picks is not None and (isinstance(max_picks, bool) or not isinstance(max_picks, int) or max_picks < 0):
        raise ValueError(f"run_epoch max_picks={max_picks!r}: must be None or an integer >= 0")
    run = pick_epoch(
        cell,
        policy,
        max_consecutive_failures=max_consecutive_failures,
        on_pick=on_pick,
        stop=None if max_picks is None else (lambda made: "max_picks" if made >= max_picks else None),
    )
    if run.outcomes:
        run.outcomes[-1].info["epoch_end"] = run.end
    if run.end in EPOCH_ENDS:
        cell.reset_scene()
    return run.outcomes


def check_scenes_come_full(epochs: Sequence[tuple[str, int]], *, who: str, hint: str) -> None:
    """Raise when the last ``MAX_EMPTY_EPOCHS`` epochs, as (end, picks made), all found their scene empty
    before any pick: the cell's reset brings no scene, and looping on would never end."""
    last = list(epochs)[-MAX_EMPTY_EPOCHS:]
    if len(last) == MAX_EMPTY_EPOCHS and all(end == "empty" and picks == 0 for end, picks in last):
        raise RuntimeError(f"{who}: {MAX_EMPTY_EPOCHS} scenes in a row were empty after a reset; {hint}")


def episode_id(scene_id: str) -> str:
    """The epoch a collected scene id belongs to (``collect_attempts`` names scenes ``<epoch>-p<pick>``)."""
    return scene_id.rsplit("-p", 1)[0]


def collect_attempts(
    *, config: object, seed: int, n_attempts: int, labeller: str, n_angles: int = 64, scene_prefix: str = ""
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
        epochs: list[tuple[str, int]] = []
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
            # the epoch asked for at least one pick, so no pick means the scene was empty from the start
            epochs.append((done[-1].info["epoch_end"] if done else "empty", len(done)))
            check_scenes_come_full(epochs, who="collect_attempts", hint="check SimConfig.n_blocks and drop_spread_m")
    return attempts
