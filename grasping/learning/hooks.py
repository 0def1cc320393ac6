"""What ``fit`` tells a live observer while it trains: plain callables, so the science imports no tracker.

A step builds them from its ctx (``grasping.live_training``): the platform logs the points to the trial's
MLflow run as they come and shows the epochs in the sweep's progress; a notebook may print them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class TrainHooks:
    """Callbacks of one ``fit``; each is optional."""

    on_epoch: Callable[[dict[str, float]], None] | None = None
    """The epoch's record (``fit``'s history entry) once its checkpoint is written."""
    on_step: Callable[[int, float], None] | None = None
    """``(step, loss)`` every ``every`` optimizer steps: the global step (counted on across epochs and
    resumes) and the mean training loss of the steps since the last call."""
    on_progress: Callable[[int, int], None] | None = None
    """``(epochs done, epochs in all)`` when training starts (a resumed run starts past 0) and after
    each epoch; the total counts the epochs a floor of steps adds (``TrainConfig.min_steps``)."""
    every: int = 20

    def __post_init__(self) -> None:
        if isinstance(self.every, bool) or not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"TrainHooks.every={self.every!r}: must be an integer >= 1")
