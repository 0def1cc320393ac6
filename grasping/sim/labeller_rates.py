"""Success rates of the scripted labellers in the simulated cell, with 95% Wilson intervals.

The issue asks for a human-like oracle that succeeds on 60-90% of its attempts and an exploring policy
that does clearly worse. This measures both under the episode protocol (pick until empty or five
failures in a row, then a new scene), exactly as data collection runs them:

    python -m grasping.sim.labeller_rates --scale cpu --attempts 400 --seeds 0 1

Failures are split by what the gripper met, which says whether they fail for physical reasons:
``blocked`` (the descent stalled on something), ``closed_empty`` (the fingers shut on nothing) and
``slipped`` (the fingers closed on something that did not come up or fell during the hold).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from grasping.episode import run_epoch
from grasping.sim.cell import SimCell
from grasping.sim.config import SimConfig
from grasping.sim.labellers import ExploringPolicy, HumanLikeOracle
from grasping.stats import wilson_interval
from grasping.types import PickOutcome

LABELLERS = ("human", "robot")


@dataclass
class Rate:
    """Attempts and successes of one labeller, with why its failures failed."""

    labeller: str
    attempts: int = 0
    successes: int = 0
    epochs: int = 0
    failures: Counter = field(default_factory=Counter)

    @property
    def rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.attempts)

    def add(self, outcome: PickOutcome) -> None:
        self.attempts += 1
        self.successes += int(outcome.success)
        if not outcome.success:
            self.failures[failure_kind(outcome)] += 1

    def merge(self, other: Rate) -> None:
        self.attempts += other.attempts
        self.successes += other.successes
        self.epochs += other.epochs
        self.failures.update(other.failures)

    def as_dict(self) -> dict:
        lo, hi = self.interval
        return {
            "labeller": self.labeller,
            "attempts": self.attempts,
            "successes": self.successes,
            "rate": round(self.rate, 4),
            "wilson95": [round(lo, 4), round(hi, 4)],
            "epochs": self.epochs,
            "failures": dict(self.failures),
        }


def failure_kind(outcome: PickOutcome) -> str:
    """What a failed pick met: ``blocked``, ``closed_empty`` or ``slipped`` (see the module docstring)."""
    if outcome.info.get("descend_blocked"):
        return "blocked"
    if outcome.info.get("opening_closed_m", 1.0) < 0.003:
        return "closed_empty"
    return "slipped"


def measure(*, config: SimConfig, labeller: str, attempts: int, seed: int, n_angles: int = 64) -> Rate:
    """Run ``labeller`` for ``attempts`` picks on scenes of ``seed`` and count its successes."""
    if labeller not in LABELLERS:
        raise ValueError(f"measure labeller={labeller!r}: allowed: {LABELLERS}")
    if isinstance(attempts, bool) or not isinstance(attempts, int) or attempts < 1:
        raise ValueError(f"measure attempts={attempts!r}: must be an integer >= 1")
    rate = Rate(labeller)
    rng = np.random.default_rng([seed, 7919])  # the labellers' own stream, as in collect_attempts
    with SimCell(config, seed=seed) as cell:
        policy = (
            HumanLikeOracle(cell, rng=rng, n_angles=n_angles)
            if labeller == "human"
            else ExploringPolicy(cell, rng=rng, n_angles=n_angles)
        )
        while rate.attempts < attempts:
            for outcome in run_epoch(cell, policy, max_picks=attempts - rate.attempts):
                rate.add(outcome)
            rate.epochs += 1
    return rate


def main(argv: list[str] | None = None) -> None:
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from grasping.presets import SCALES, scale  # the scales and their variants (it imports the networks' configs)

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", default="cpu", choices=SCALES)
    ap.add_argument("--attempts", type=int, default=400, help="attempts per labeller and seed")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--labellers", nargs="+", default=list(LABELLERS), choices=LABELLERS)
    args = ap.parse_args(argv)
    config = scale(args.scale).sim
    totals = {name: Rate(name) for name in args.labellers}
    with Progress() as progress:
        task = progress.add_task("labeller picks", total=len(totals) * len(args.seeds))
        for name in totals:
            for seed in args.seeds:
                r = measure(config=config, labeller=name, attempts=args.attempts, seed=seed)
                totals[name].merge(r)
                progress.advance(task)
    table = Table(title=f"labeller success at the {args.scale} scale (seeds {args.seeds})")
    for col in ("labeller", "attempts", "success", "95% Wilson", "epochs", "failures"):
        table.add_column(col)
    for t in totals.values():
        lo, hi = t.interval
        table.add_row(
            t.labeller,
            str(t.attempts),
            f"{t.rate:.3f}",
            f"[{lo:.3f}, {hi:.3f}]",
            str(t.epochs),
            ", ".join(f"{k} {v}" for k, v in sorted(t.failures.items())),
        )
    Console().print(table)
    print(json.dumps({"scale": args.scale, "seeds": args.seeds, **{n: t.as_dict() for n, t in totals.items()}}))


if __name__ == "__main__":
    main()
