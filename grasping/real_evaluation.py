"""The paper's real-world evaluation as a step: alternating epochs teacher -> student on one cell, resumable.

Each epoch starts from a scene reset and picks with one model (16 deployment angles, argmax) until the
graspable area is empty (98% background) or five failures in a row; the next epoch goes to the next
model in ``model_paths`` order, so teacher and student alternate on scenes drawn the same way. The picking
is ``grasping.episode.pick_epoch``, the loop the simulated evaluation runs too. Success rates carry 95%
Wilson intervals.

Robot time comes in slots, so the evaluation is a job that stops and resumes: every event (session,
epoch start, pick, epoch end, fault) is appended to a ledger, ``picks.jsonl`` in ``ctx.checkpoint_dir``,
and flushed to disk before the next motion. A call reads the ledger, rebuilds where the job stands (which
epoch, which model, failures in a row) and continues; a pick is appended once, after it was measured, so
none is lost or counted twice. Between picks it asks ``ctx.keep_going`` whether its slot still has time.
A ``CellFault`` (protective stop, e-stop, lost link) ends the session as ``interrupted``: the ledger keeps
every pick; the faulted epoch is closed (its scene may have been disturbed) and the next session starts a
new epoch from a reset. Every pick is logged as metrics (step = pick index) and recorded with rerun.
"""

from __future__ import annotations

import functools
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from grasping.cell import Cell
from grasping.context import StepContext
from grasping.episode import EPOCH_ENDS, EVALUATION_ROLE, check_scenes_come_full, pick_epoch
from grasping.learning.persist import load_model
from grasping.policy import GraspPolicy
from grasping.presets import scale as scale_named
from grasping.real.faults import CellFault
from grasping.stats import wilson_interval

LEDGER = "picks.jsonl"


@runtime_checkable
class CellStepContext(StepContext, Protocol):
    """A step context that also lends a cell and knows the slot's end (the cell service's job context)."""

    @property
    def cell(self) -> Cell: ...

    def keep_going(self, *, picks_done: int, epochs_done: int) -> bool:
        """Called between picks with the job's totals: records progress; False when the slot must end."""
        ...


class Ledger:
    """The append-only, fsynced record of one evaluation job (one JSON object per line)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.events: list[dict[str, Any]] = []
        if self.path.exists():
            lines = self.path.read_text().splitlines()
            for i, line in enumerate(lines):
                try:
                    self.events.append(json.loads(line))
                except json.JSONDecodeError:
                    # only a line torn by a crash mid-write may be dropped: it was never acknowledged
                    if i != len(lines) - 1:
                        raise ValueError(f"{self.path}: line {i + 1} is not JSON; the ledger is corrupt") from None
            if lines and not self.path.read_text().endswith("\n"):
                self.path.write_text("".join(json.dumps(e) + "\n" for e in self.events))

    def append(self, event: dict[str, Any]) -> None:
        event = {**event, "t": round(time.time(), 3)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps(event) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.events.append(event)

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["type"] == kind]

    @property
    def picks(self) -> list[dict[str, Any]]:
        return self.of("pick")

    @property
    def epochs_done(self) -> int:
        return len(self.of("epoch_end"))

    def open_epoch(self) -> dict[str, Any] | None:
        """The started epoch that has not ended, if any."""
        starts, ends = self.of("epoch"), {e["epoch"] for e in self.of("epoch_end")}
        return starts[-1] if starts and starts[-1]["epoch"] not in ends else None

    def failures_in_a_row(self, epoch: int) -> int:
        n = 0
        for p in reversed([p for p in self.picks if p["epoch"] == epoch]):
            if p["success"]:
                break
            n += 1
        return n


@dataclass
class _Score:
    attempts: int = 0
    successes: int = 0
    epochs: int = 0

    def metrics(self, name: str) -> dict[str, float]:
        lo, hi = wilson_interval(self.successes, self.attempts)
        rate = self.successes / self.attempts if self.attempts else float("nan")
        return {
            f"{name}_success_rate": rate,
            f"{name}_ci_low": lo,
            f"{name}_ci_high": hi,
            f"{name}_attempts": float(self.attempts),
        }


def _scores(ledger: Ledger, names: list[str]) -> dict[str, _Score]:
    scores = {n: _Score() for n in names}
    for p in ledger.picks:
        s = scores[p["model"]]
        s.attempts += 1
        s.successes += int(p["success"])
    for e in ledger.of("epoch_end"):
        scores[e["model"]].epochs += 1
    return scores


def _check_target(picks: int | None, epochs: int | None) -> None:
    for name, v in (("picks", picks), ("epochs", epochs)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"evaluate_on_cell {name}={v!r}: must be a whole number of at least 1 (or omitted)")
    if picks is None and epochs is None:
        raise ValueError("evaluate_on_cell: give picks or epochs (or both): when the evaluation is complete")


def evaluate_on_cell(
    ctx: CellStepContext,
    *,
    model_paths: dict[str, str] | None = None,
    picks: int | None = None,
    epochs: int | None = None,
    max_consecutive_failures: int = 5,
    n_angles_deploy: int = 16,
    record: bool = True,
) -> dict[str, Any]:
    """Run (or continue) the alternating real evaluation of ``model_paths`` (name -> model file, in
    alternation order: teacher first) on ``ctx.cell`` until ``picks`` picks or ``epochs`` epochs in all.

    Returns the job's totals so far and ``status``: ``done``, ``paused`` (the slot ended) or
    ``interrupted`` (a cell fault; ``fault`` says which)."""
    if not model_paths:
        raise ValueError("evaluate_on_cell model_paths: give at least one model (name -> model file)")
    _check_target(picks, epochs)
    if (
        isinstance(max_consecutive_failures, bool)
        or not isinstance(max_consecutive_failures, int)
        or max_consecutive_failures < 1
    ):
        raise ValueError(
            f"evaluate_on_cell max_consecutive_failures={max_consecutive_failures!r}: must be an integer >= 1"
        )
    if not isinstance(ctx, CellStepContext):
        raise TypeError(
            "evaluate_on_cell needs a ctx with a cell and keep_going(): run it from a booked slot "
            "(`ablations cell book`), not as a sweep trial"
        )
    torch.set_num_threads(max(1, int(ctx.cpus)))
    sc = scale_named(ctx.scale)
    names = list(model_paths)
    ledger = Ledger(ctx.checkpoint_dir / LEDGER)
    started = ledger.of("job")
    if started and started[0]["models"] != names:
        raise ValueError(
            f"evaluate_on_cell: this job was started with models {started[0]['models']}, not {names}; "
            "book a new job to evaluate other models"
        )
    if not started:
        ledger.append({"type": "job", "models": names, "picks": picks, "epochs": epochs})
    session = len(ledger.of("session"))
    ledger.append({"type": "session", "n": session, "picks_before": len(ledger.picks)})
    cell = ctx.cell
    policies = {
        n: GraspPolicy(
            load_model(p), workspace=cell.workspace, n_angles_deploy=n_angles_deploy, n_angles_model=sc.n_angles
        )
        for n, p in model_paths.items()
    }
    ctx.log_params(
        {
            "models": names,
            "picks_target": picks,
            "epochs_target": epochs,
            "max_consecutive_failures": max_consecutive_failures,
            "n_angles_deploy": n_angles_deploy,
        }
    )
    run = _Session(
        ctx=ctx,
        cell=cell,
        ledger=ledger,
        policies=policies,
        session=session,
        record=record,
        max_failures=max_consecutive_failures,
    )
    status, fault = run.loop(picks=picks, epochs=epochs)
    ctx.log_artifact(ledger.path, "ledger")
    scores = _scores(ledger, names)
    result: dict[str, Any] = {
        "role": EVALUATION_ROLE,
        "status": status,
        "fault": fault,
        "picks_done": len(ledger.picks),
        "epochs_done": ledger.epochs_done,
        "picks_this_session": run.picks_made,
        "sessions": session + 1,
        "table": {},
    }
    for n, s in scores.items():
        m = s.metrics(n)
        ctx.log_metrics(m)
        result.update({k: v for k, v in m.items()})
        result[f"{n}_epochs"] = s.epochs
        result["table"][f"{n}_success"] = m[f"{n}_success_rate"]
        result["table"][f"{n}_95ci"] = f"{m[f'{n}_ci_low']:.3f}-{m[f'{n}_ci_high']:.3f}"
        result["table"][f"{n}_picks"] = s.attempts
    return result


@dataclass
class _Session:
    """One call's worth of picking: from the ledger's state until the target, the slot's end or a fault."""

    ctx: CellStepContext
    cell: Cell
    ledger: Ledger
    policies: dict[str, GraspPolicy]
    session: int
    record: bool
    max_failures: int
    picks_made: int = 0
    _recorder: Any = None
    _rrd: Path | None = None

    def _done(self, picks: int | None, epochs: int | None) -> bool:
        return (picks is not None and len(self.ledger.picks) >= picks) or (
            epochs is not None and self.ledger.epochs_done >= epochs
        )

    def loop(self, *, picks: int | None, epochs: int | None) -> tuple[str, dict[str, Any] | None]:
        led = self.ledger

        def stop(_made: int) -> str | None:  # asked before every observation, the slot's clock included
            if self._done(picks, epochs):
                return "done"
            if not self.ctx.keep_going(picks_done=len(led.picks), epochs_done=led.epochs_done):
                return "paused"
            return None

        try:
            while True:
                epoch = led.open_epoch()
                try:
                    if epoch is None:
                        if (reason := stop(0)) is not None:
                            return reason, None
                        self._start_epoch()
                        continue
                    policy = self.policies[epoch["model"]]
                    run = pick_epoch(
                        self.cell,
                        policy,
                        max_consecutive_failures=self.max_failures,
                        stop=stop,
                        failures=led.failures_in_a_row(epoch["epoch"]),  # a resumed epoch goes on counting
                        on_pick=functools.partial(self._picked, epoch, policy),
                    )
                    if run.end not in EPOCH_ENDS:
                        return run.end, None
                    self._end_epoch(epoch, run.end)
                except CellFault as exc:
                    fault = {"kind": exc.kind.value, "message": exc.message, "recoverable": exc.recoverable}
                    led.append({"type": "fault", "session": self.session, **fault})
                    if epoch is not None:
                        self._end_epoch(epoch, "fault")
                    return "interrupted", fault
        finally:
            self._close_recorder()

    def _start_epoch(self) -> None:
        """Reset the scene and open the next epoch, for the next model in turn."""
        led, names = self.ledger, list(self.policies)
        check_scenes_come_full(
            [(e["end"], e["picks"]) for e in led.of("epoch_end")],
            who="evaluate_on_cell",
            hint="check the cell's reset sequence",
        )
        self.cell.reset_scene()
        n = len(led.of("epoch"))
        led.append({"type": "epoch", "epoch": n, "model": names[n % len(names)], "session": self.session})

    def _picked(self, epoch: dict[str, Any], policy: GraspPolicy, obs: Any, grasp: Any, outcome: Any) -> None:
        """Append a measured pick to the ledger, then log and record it."""
        led, e, name = self.ledger, epoch["epoch"], epoch["model"]
        index = len(led.picks)
        k = sum(1 for p in led.picks if p["epoch"] == e)
        led.append(
            {
                "type": "pick",
                "i": index,
                "epoch": e,
                "k": k,
                "model": name,
                "session": self.session,
                "success": bool(outcome.success),
                "row": grasp.row,
                "col": grasp.col,
                "angle_index": grasp.angle_index,
                "n_angles": grasp.n_angles,
                "score": grasp.score,
                "pose": [float(v) for v in outcome.pose],
            }
        )
        self.picks_made += 1
        self.ctx.log_metrics(
            {
                "pick_success": float(outcome.success),
                f"{name}_pick_success": float(outcome.success),
                "pick_epoch": float(e),
            },
            step=index,
        )
        if self.record:
            self._recorder_for(epoch).log_pick(
                index=k,
                obs=obs,
                grasp=grasp,
                outcome=outcome,
                affordance=policy.scores(obs.depth_m)[grasp.angle_index],
                scene=obs.info.get("scene") if hasattr(obs.info.get("scene"), "to_mesh") else None,
            )

    def _end_epoch(self, epoch: dict[str, Any], end: str) -> None:
        led, e, name = self.ledger, epoch["epoch"], epoch["model"]
        made = [p for p in led.picks if p["epoch"] == e]
        led.append(
            {"type": "epoch_end", "epoch": e, "model": name, "end": end, "picks": len(made), "session": self.session}
        )
        self._close_recorder()
        score = _scores(led, list(self.policies))[name]
        self.ctx.log_metrics(score.metrics(name), step=e)

    def _recorder_for(self, epoch: dict[str, Any]) -> Any:
        from grasping.viz import EpisodeRecorder  # rerun only where episodes are recorded

        path = self.ctx.workdir / "episodes" / f"{epoch['model']}-epoch{epoch['epoch']:04d}-s{self.session:03d}.rrd"
        if self._rrd != path:
            self._close_recorder()
            self._recorder = EpisodeRecorder(path, workspace=self.cell.workspace, name=path.stem)
            self._rrd = path
        return self._recorder

    def _close_recorder(self) -> None:
        if self._recorder is not None:
            self._recorder.close()
            self.ctx.log_episode(self._rrd)
            self._recorder, self._rrd = None, None


def summarise_ledger(path: Path | str) -> dict[str, Any]:
    """Per-model attempts, successes and Wilson intervals of a ledger file (for reports and tests)."""
    ledger = Ledger(Path(path))
    job = ledger.of("job")
    names = job[0]["models"] if job else sorted({p["model"] for p in ledger.picks})
    out: dict[str, Any] = {
        "picks": len(ledger.picks),
        "epochs": ledger.epochs_done,
        "indices": [p["i"] for p in ledger.picks],
    }
    for n, s in _scores(ledger, names).items():
        out[n] = s.metrics(n) | {"successes": s.successes, "epochs": s.epochs}
    out["mean_success"] = float(np.mean([p["success"] for p in ledger.picks])) if ledger.picks else float("nan")
    return out
