"""A tiny in-memory ctx that satisfies grasping.context.StepContext, for testing steps without the platform."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class InlineUpstream:
    stage: str
    params: Mapping[str, Any]
    result: Mapping[str, Any]
    artifact_root: Path
    name: str = ""

    def artifact(self, path: str) -> Path:
        local = self.artifact_root / path
        if not local.exists():
            raise FileNotFoundError(f"upstream {self.stage!r} logged no artifact {path!r}")
        return local


@dataclass
class InlineContext:
    root: Path
    scale: str = "smoke"
    seed: int = 0
    cpus: int = 1
    upstreams: dict[str, InlineUpstream] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    metrics: list[tuple[dict[str, float], int | None]] = field(default_factory=list)
    episodes: list[Path] = field(default_factory=list)
    progress: list[tuple[float, float, str]] = field(default_factory=list)
    """Every ``report_progress`` as (done, total, unit)."""
    system_metrics: bool = False
    models: dict[str, dict[str, Any]] = field(default_factory=dict)
    """What ``log_model`` was given, by name: the module and the keywords (signature, metadata)."""
    registered: dict[str, InlineUpstream] = field(default_factory=dict)
    """``models:/NAME@ALIAS`` -> the trial it names, for ``registered_model``."""

    def __post_init__(self) -> None:
        for sub in ("work", "checkpoints", "artifacts"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    @property
    def workdir(self) -> Path:
        return self.root / "work"

    @property
    def checkpoint_dir(self) -> Path:
        return self.root / "checkpoints"

    @property
    def artifact_root(self) -> Path:
        return self.root / "artifacts"

    def upstream(self, stage: str) -> InlineUpstream:
        return self.upstreams[stage]

    def gathered(self, stage: str) -> list[InlineUpstream]:
        found = [up for key, up in self.upstreams.items() if up.stage == stage and key != stage]
        if not found:
            raise KeyError(f"gathers no trials of {stage!r}")
        return found

    def log_params(self, params: Mapping[str, Any]) -> None:
        self.params.update(params)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None, *, batched: bool = False) -> None:
        self.metrics.append((dict(metrics), step))

    def report_progress(self, *, done: float, total: float, unit: str) -> None:
        self.progress.append((done, total, unit))

    def log_system_metrics(self) -> None:
        self.system_metrics = True

    def log_artifact(self, local_path: Path, artifact_path: str | None = None) -> None:
        local_path = Path(local_path)
        dest = self.artifact_root / (artifact_path or "")
        dest.mkdir(parents=True, exist_ok=True)
        if local_path.is_dir():
            shutil.copytree(local_path, dest, dirs_exist_ok=True)
        else:
            shutil.copy2(local_path, dest / local_path.name)

    def log_episode(self, rrd_path: Path) -> None:
        self.log_artifact(rrd_path, "episodes")
        self.episodes.append(self.artifact_root / "episodes" / Path(rrd_path).name)

    def log_model(self, model: Any, *, name: str, **kwargs: Any) -> str:
        self.models[name] = {"model": model, **kwargs}
        return f"models:/inline-{name}"

    def registered_model(self, uri: str, *, field: str = "models") -> InlineUpstream:
        if uri not in self.registered:
            raise ValueError(f"{field}: {uri!r}: no such registered model alias")
        return self.registered[uri]

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Iterable[Any],
        *,
        num_workers: int | None = None,
        on_done: Callable[[Any, Any], None] | None = None,
    ) -> list[Any]:
        items = list(items)
        out = [fn(item) for item in items]
        for item, result in zip(items, out) if on_done is not None else ():
            on_done(item, result)
        return out

    def serve(
        self, factory: Callable[[], Callable[[list], list]], *, max_batch: int = 64, max_wait_ms: float = 2.0
    ) -> Any:
        return contextlib.nullcontext(factory())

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
        from grasping.data import iter_row_batches

        fn = fn_class(**fn_kwargs)
        return [fn(batch) for batch in iter_row_batches(dataset, columns=columns, rows_per_batch=rows_per_batch)]

    def as_upstream(self, stage: str, result: Mapping[str, Any]) -> InlineUpstream:
        """This trial, seen by a downstream trial."""
        return InlineUpstream(stage=stage, params=dict(self.params), result=result, artifact_root=self.artifact_root)
