"""An upstream trial as a step reads it: the driver's ``UpstreamInfo`` (picklable, shipped to the worker)
and the worker's ``UpstreamRun`` (``ctx.upstream(input)``): stage, params, result, and artifacts
downloaded once per node into a cache, published atomically so that concurrent readers never see a
partial copy."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mlflow.artifacts
from mlflow import MlflowClient


@dataclass(frozen=True)
class UpstreamInfo:
    """The driver's description of one finished upstream trial (picklable, shipped to the worker)."""

    stage: str
    key: str
    run_id: str
    params: Mapping[str, Any]
    result: Mapping[str, Any]
    name: str = ""
    """The trial's display name, e.g. ``teacher[label_fraction=0.1,seed=0]`` (how a gathered trial is named)."""


class UpstreamRun:
    """A finished upstream trial: its stage, params (seed included), result and artifacts."""

    def __init__(
        self,
        info: UpstreamInfo,
        *,
        tracking_uri: str,
        cache_root: Path,
        on_read: Callable[[UpstreamRun, str, Path], None] | None = None,
    ) -> None:
        """``on_read(self, path, local)``: told of every artifact read (the trial logs Parquet ones as inputs)."""
        self._info = info
        self._uri = tracking_uri
        self._cache = cache_root
        self._on_read = on_read

    @property
    def stage(self) -> str:
        return self._info.stage

    @property
    def name(self) -> str:
        """The trial's display name (its stage when the driver gave none)."""
        return self._info.name or self._info.stage

    @property
    def key(self) -> str:
        return self._info.key

    @property
    def run_id(self) -> str:
        return self._info.run_id

    @property
    def params(self) -> Mapping[str, Any]:
        return self._info.params

    @property
    def result(self) -> Mapping[str, Any]:
        return self._info.result

    def artifact(self, path: str) -> Path:
        """A local copy of artifact ``path`` of the upstream run, cached by run id and path."""
        target = self._fetch(path)
        if self._on_read is not None:
            self._on_read(self, path.strip("/"), target)
        return target

    def _fetch(self, path: str) -> Path:
        rel = path.strip("/")
        target = self._cache / self.run_id / rel
        if target.exists():
            return target
        staging = self._cache / self.run_id / f".partial-{uuid.uuid4().hex}"
        staging.mkdir(parents=True, exist_ok=True)
        try:
            try:
                local = mlflow.artifacts.download_artifacts(
                    run_id=self.run_id, artifact_path=rel, dst_path=str(staging), tracking_uri=self._uri
                )
            except Exception as e:  # noqa: BLE001 - turn a missing artifact into a readable error
                listed = [f.path for f in MlflowClient(tracking_uri=self._uri).list_artifacts(self.run_id)]
                raise FileNotFoundError(
                    f"upstream {self.stage} (run {self.run_id}) has no artifact {rel!r}; it has: {listed} ({e})"
                ) from e
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                # Atomic publish: concurrent trials reading the same artifact never see a partial copy.
                os.replace(local, target)
            except OSError:
                if not target.exists():
                    raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return target
