"""What every step function shares: its start (threads, scale), its seeds, where a model is logged."""

from __future__ import annotations

import numpy as np
import torch

from grasping.context import StepContext
from grasping.presets import Scale, scale as scale_named

MODEL_FILE = "model/model.pt"
"""The artifact path of a trained network (``grasping.learning.persist``'s file)."""


def begin(ctx: StepContext) -> Scale:
    """Start a step: one torch thread per CPU the trial was given (two cores shared by several workers
    must not be oversubscribed); the scale it runs at."""
    torch.set_num_threads(max(1, int(ctx.cpus)))
    return scale_named(ctx.scale)


def derived_seed(ctx: StepContext, *salt: int) -> int:
    """A seed for one use within a trial: the trial's seed and ``salt`` through a SeedSequence."""
    return int(np.random.SeedSequence([int(ctx.seed), *salt]).generate_state(1)[0] % 2**31)
