"""The seam between the science and the platform: what a step function may ask of its ``ctx``.

Step functions (the ones study files name as ``grasping.studies:NAME``, and the real cell's
``grasping.real_evaluation:evaluate_on_cell``) are plain functions ``step(ctx, **params) -> dict``. The
platform (``ablations``) passes a ctx that satisfies ``StepContext`` and wraps the call for Ray; the cell
service's booked job passes one that also lends the cell (``grasping.real_evaluation.CellStepContext``);
tests pass a tiny in-memory ctx. Nothing here imports ray or mlflow.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

T = TypeVar("T")
R = TypeVar("R")


@runtime_checkable
class Upstream(Protocol):
    """A finished trial that this trial depends on."""

    @property
    def stage(self) -> str: ...

    @property
    def name(self) -> str:
        """The trial's display name, e.g. ``teacher[label_fraction=0.1,seed=0]``."""
        ...

    @property
    def params(self) -> Mapping[str, Any]:
        """The upstream trial's parameters (grid values and fixed params, ``seed`` included)."""
        ...

    @property
    def result(self) -> Mapping[str, Any]:
        """The JSON-able dict that the upstream step returned."""
        ...

    def artifact(self, path: str) -> Path:
        """A local copy of a file or directory the upstream trial logged at artifact ``path``."""
        ...


@runtime_checkable
class StepContext(Protocol):
    """Services a step may use. Everything is keyword-friendly and returns plain values."""

    @property
    def scale(self) -> str:
        """Preset name: ``smoke``, ``cpu`` or ``paper``."""
        ...

    @property
    def seed(self) -> int: ...

    @property
    def cpus(self) -> int:
        """CPUs this trial was given: steps size their thread pools by it (``torch.set_num_threads``)."""
        ...

    @property
    def workdir(self) -> Path:
        """A scratch directory private to this trial attempt."""
        ...

    @property
    def checkpoint_dir(self) -> Path:
        """A directory whose contents survive a retry of this trial (for resuming long training)."""
        ...

    def upstream(self, stage: str) -> Upstream:
        """The one trial of ``stage`` (named in this stage's ``needs``) that feeds this trial."""
        ...

    def gathered(self, stage: str) -> list[Upstream]:
        """Every trial of a stage this one gathers (the stage's ``gather`` in the study file): e.g. the
        teachers of every label fraction, for one evaluation of them all."""
        ...

    def log_params(self, params: Mapping[str, Any]) -> None: ...

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None, *, batched: bool = False) -> None:
        """Metrics at ``step``, readable while the trial runs; ``batched``: frequent points (a loss every few
        steps) sent together within seconds rather than one request each."""
        ...

    def report_progress(self, *, done: float, total: float, unit: str) -> None:
        """How far the step is, e.g. ``done=3, total=8, unit="epoch"``: the sweep shows it with an ETA."""
        ...

    def log_system_metrics(self) -> None:
        """Record this machine's CPU, memory, disk and GPU use into the run until the step ends (training)."""
        ...

    def log_artifact(self, local_path: Path, artifact_path: str | None = None) -> None:
        """Log a file or a directory (its contents) under ``artifact_path``."""
        ...

    def log_episode(self, rrd_path: Path) -> None:
        """Log a rerun recording of an episode, so that ``ablations replay`` finds it."""
        ...

    def log_model(self, model: Any, *, name: str, **kwargs: Any) -> str:
        """Log a torch module as an MLflow model named ``name`` (``mlflow.pytorch.log_model``'s keywords:
        ``metadata``...; ``signature`` as plain data, ``{"inputs": [{"name", "dtype", "shape"}, ...],
        "outputs": [...]}``); its URI. The platform registers it under the study and stage."""
        ...

    def registered_model(self, uri: str, *, field: str = "models") -> Upstream:
        """The trial behind a registered model ``models:/NAME@ALIAS``, read as an upstream trial; a
        ``ValueError`` naming ``field`` and the value where it names no model."""
        ...

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_workers: int | None = None,
        on_done: Callable[[T, R], None] | None = None,
    ) -> list[R]:
        """Apply a picklable ``fn`` to every item, possibly in parallel on a pool; results in item order.
        ``on_done(item, result)`` runs in the step's process as each item finishes (to count progress)."""
        ...

    def serve(
        self, factory: Callable[[], Callable[[list], list]], *, max_batch: int = 64, max_wait_ms: float = 2.0
    ) -> AbstractContextManager[Callable[[list], list]]:
        """A batching service for the duration of a ``with`` block: one process builds ``fn = factory()``
        once (on the trial's GPUs, if it has any) and answers the picklable handle it yields,
        ``handle(items) -> results``, from any process of the trial's pool, calling ``fn`` on the items
        of every waiting request at once (at most ``max_batch``)."""
        ...

    def map_batches(
        self,
        fn_class: type,
        *,
        dataset: Path,
        fn_kwargs: Mapping[str, Any],
        columns: list[str],
        rows_per_batch: int = 64,
        num_workers: int | None = None,
    ) -> list[dict[str, Any]]:
        """Stream the rows of the Parquet dataset directory ``dataset`` (only ``columns``) in batches
        through workers that each build ``fn_class(**fn_kwargs)`` once and call it on every batch (a dict
        of columns); returns the dicts of columns the calls returned, in no particular order. The
        platform runs it on Ray Data, so a large set is labelled by a pool without loading it whole."""
        ...
