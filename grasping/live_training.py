"""A training step's live log: its epochs, its loss every few steps and its progress, as ``fit`` runs.

Before, a step logged its whole history when training ended, so nothing of a running trial was readable.
``LiveTraining(ctx).hooks`` go to ``fit``: each epoch's record is logged at step ``epoch`` the moment its
checkpoint is written (the metric names and steps the history always had, so every reader of the runs
reads the same values), ``step_loss`` every ``every`` optimizer steps at the global step (queued: one
request every few seconds), and the epochs done as the trial's progress. It also switches the run's
system metrics on. ``finish(history)`` logs the epochs this attempt did not train itself: the ones a
resumed run took from its checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from grasping.context import StepContext
from grasping.learning.hooks import TrainHooks

STEP_LOSS = "step_loss"
"""Mean training loss of the last ``every`` optimizer steps, stepped by the global step (``train_loss``
stays the epoch's mean, stepped by the epoch)."""
EVERY = 10
"""Optimizer steps per ``step_loss`` point."""


def _finite(metrics: Mapping[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in metrics.items() if np.isfinite(v)}


class LiveTraining:
    """The hooks of one training step's ``fit``, logging into its ctx."""

    def __init__(self, ctx: StepContext, *, every: int = EVERY) -> None:
        self._ctx = ctx
        self._every = every
        self._logged: set[int] = set()
        ctx.log_system_metrics()

    @property
    def hooks(self) -> TrainHooks:
        return TrainHooks(on_epoch=self._epoch, on_step=self._step, on_progress=self._progress, every=self._every)

    def _epoch(self, record: dict[str, float]) -> None:
        epoch = int(record["epoch"])
        self._ctx.log_metrics(_finite(record), step=epoch)
        self._logged.add(epoch)

    def _step(self, step: int, loss: float) -> None:
        if np.isfinite(loss):
            self._ctx.log_metrics({STEP_LOSS: loss}, step=step, batched=True)

    def _progress(self, done: int, total: int) -> None:
        self._ctx.report_progress(done=done, total=total, unit="epoch")

    def finish(self, history: list[dict[str, float]]) -> None:
        """Log the epochs of ``history`` not logged as they ran (those a resumed run read from its checkpoint)."""
        for epoch, metrics in enumerate(history):
            if epoch not in self._logged:
                self._ctx.log_metrics(_finite(metrics), step=epoch)
                self._logged.add(epoch)
