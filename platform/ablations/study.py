"""What a study file says, once validated: the frozen ``Study``, its stages (``Stage``), their ``Resources``,
and ``SpecError``, the one-line error of a study file that is not valid (``ablations.spec`` makes both)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# A lost worker or node is the cluster's fault, not the step's: rerun the trial (it resumes from its
# checkpoint dir). An exception the step raises is retried only when the stage lists it.
DEFAULT_RETRIES = 2
# Planned trials at most, unless the study raises it (max_trials): far above any real study (the
# largest here plans 25), low enough that a typo'd grid is refused in a second, not after minutes of
# planning gigabytes.
DEFAULT_MAX_TRIALS = 10_000


class SpecError(ValueError):
    """A study file is invalid; ``str()`` is one line ``file:line: field: what is wrong``."""

    def __init__(self, *, file: Path | str, path: str, message: str, line: int | None = None) -> None:
        self.file = str(file)
        self.path = path
        self.line = line
        self.message = message
        where = f"{self.file}:{line}" if line is not None else self.file
        super().__init__(f"{where}: {path or '<top level>'}: {message}" if path else f"{where}: {message}")


@dataclass(frozen=True)
class Resources:
    """What one trial of a stage reserves on the cluster."""

    cpus: float = 1.0
    """CPUs per trial (Ray ``num_cpus``); ``ctx.cpus`` is this rounded down, at least 1."""
    gpus: float = 0.0
    """GPUs per trial (Ray ``num_gpus``)."""
    custom: Mapping[str, float] = field(default_factory=dict)
    """Custom Ray resources, e.g. ``{"robot_cell": 1}``."""
    actors: int | str = 0
    """Actors of a trial's ``ctx.map`` pool, each reserving 1 CPU of its own anywhere on the cluster
    (the trial's own CPUs are lent to them while it waits); ``"auto"``: one per CPU of the cluster; 0:
    the pool shares the trial's CPUs, one actor per CPU."""

    def __post_init__(self) -> None:
        if self.cpus <= 0:
            raise ValueError(f"resources.cpus={self.cpus}: must be > 0")
        if self.gpus < 0:
            raise ValueError(f"resources.gpus={self.gpus}: must be >= 0")


@dataclass(frozen=True)
class Stage:
    """One stage of a study: a step function, its fixed params, a grid, and how to run it."""

    name: str
    """Stage name, unique in the study."""
    step: str
    """Import path ``module:function``."""
    needs: tuple[str, ...]
    """Upstream stage names."""

    params: Mapping[str, Any]
    """Fixed keyword parameters."""
    grid: Mapping[str, tuple[Any, ...]]
    """Parameter -> values; the cartesian product gives one trial each."""
    resources: Resources
    """Per-trial reservation."""
    retries: int = DEFAULT_RETRIES
    """Ray ``max_retries``: reruns after a lost worker or node (and after the listed exceptions)."""
    retry_exceptions: tuple[str, ...] = ()
    """Exception class names (builtin or ``module.Class``) the step raises that are retried too; any other
    exception fails the trial at once."""
    max_concurrent: int | None = None
    """Driver-enforced bound on running trials of this stage."""
    exclude: tuple[Mapping[str, Any], ...] = ()
    """Trials left out of the plan: one whose labels (grid values along its lineage, ``seed``) match every
    item of one of these mappings, e.g. ``{top_n: 1}`` where a variant cannot differ at n = 1."""
    gather: tuple[str, ...] = ()
    """Upstream stages whose every trial of the same seed feeds each trial of this one (e.g. an evaluation
    of the teachers and students of every grid point at once); the step finds them by ``ctx.gathered``."""
    input_map: Mapping[str, str] = field(default_factory=dict)
    """Input name -> needed stage: the step reads the stage's trial as ``ctx.upstream(input)``
    (``ablations.inputs``); a list of needs in the file maps each stage to its own name."""

    def input_name(self, stage: str) -> str:
        """The name the step reads needed ``stage`` by (its own where the map does not rename it)."""
        return next((name for name, s in self.input_map.items() if s == stage), stage)

    @property
    def inputs(self) -> tuple[str, ...]:
        """Every upstream stage: ``needs`` then ``gather``."""
        return (*self.needs, *self.gather)


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    name: str
    """Sweep / MLflow experiment name."""
    description: str
    """Free text."""
    scale: str
    """Default scale preset passed as ``ctx.scale``."""
    seeds: tuple[int, ...]
    """Every root trial runs once per seed."""
    stages: Mapping[str, Stage]
    """Stages in file order."""
    summary: tuple[str, ...]
    """Stages whose results form the final table."""
    path: Path
    """The file it was loaded from."""
    step_modules: tuple[str, ...] = ()
    """Modules (or packages) outside the project that its steps may come from."""
    max_trials: int = DEFAULT_MAX_TRIALS
    """The most trials its plan may have (``ablations.plan`` refuses more)."""
    scales: tuple[str, ...] = ()
    """The scales its step modules declare in common (``ablations.scales``); ``()``: any name."""

    def downstream(self, stage: str) -> set[str]:
        """``stage`` and every stage that (transitively) needs it."""
        out = {stage}
        changed = True
        while changed:
            changed = False
            for s in self.stages.values():
                if s.name not in out and out.intersection(s.inputs):
                    out.add(s.name)
                    changed = True
        return out

    def topological(self) -> list[str]:
        """Stage names so that every stage comes after its needs (file order among equals)."""
        done: list[str] = []
        while len(done) < len(self.stages):
            for s in self.stages.values():
                if s.name not in done and all(n in done for n in s.inputs):
                    done.append(s.name)
                    break
        return done
