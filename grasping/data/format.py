"""The on-disk dataset: a directory of Parquet shards, one row per grasp attempt.

Layout::

    DIR/_dataset.json          format, version, workspace, n_angles, image height/width
    DIR/part-00000.parquet     shard 0 (the same facts again in its schema metadata, key ``grasping.dataset``)
    DIR/part-00001.parquet     ...

Columns: ``scene_id`` string, ``depth`` binary, ``rgb`` binary (nullable), ``row``/``col``/``angle_index``/
``n_angles`` int32, ``success`` bool, ``source`` string. Images are raw little-endian bytes in C order:
depth float32 (H, W) metres, rgb uint8 (H, W, 3); H and W come from the metadata. Binary beats a
fixed-size list here: a Parquet list stores repetition/definition levels for every pixel, which made it
1.5-3x slower to read in our measurement (256 heightmaps of 338 px), while zstd compresses the binary
pages as well. ``ray.data.read_parquet(DIR)`` reads the shards (it skips ``_``/``.`` files); a row's
depth is ``np.frombuffer(row["depth"], "<f4").reshape(H, W)``.

Safety: every shard is written to a hidden temporary file, flushed, then published under a fresh name with a
hard link (never overwriting a shard, even under a concurrent appender); a failed call removes its
temporaries and publishes nothing. Readers ignore the hidden temporaries. This module defines the format
and writes it; ``grasping.data.reader`` reads and checks it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from grasping.data.table import GraspTable
from grasping.geometry import AngleGrid, Workspace
from grasping.types import Attempt

FORMAT_NAME = "grasping-student/attempts"
FORMAT_VERSION = 1
INFO_FILE = "_dataset.json"
META_KEY = b"grasping.dataset"
_SHARD_RE = re.compile(r"^part-(\d{5,})\.parquet$")

SCHEMA = pa.schema(
    [
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("depth", pa.binary(), nullable=False),
        pa.field("rgb", pa.binary(), nullable=True),
        pa.field("row", pa.int32(), nullable=False),
        pa.field("col", pa.int32(), nullable=False),
        pa.field("angle_index", pa.int32(), nullable=False),
        pa.field("n_angles", pa.int32(), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
    ]
)
REQUIRED_COLUMNS = tuple(f.name for f in SCHEMA if f.name != "rgb")


class DatasetError(ValueError):
    """A dataset file that breaks the format; names the file, the row (within the file) and the field."""

    def __init__(self, problem: str, *, file: Path | str, row: int | None = None, field: str | None = None) -> None:
        self.file, self.row, self.field, self.problem = str(file), row, field, problem
        where = self.file + (f": row {row}" if row is not None else "") + (f", field '{field}'" if field else "")
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class DatasetInfo:
    """Dataset-wide facts stored with every dataset."""

    workspace: Workspace
    n_angles: int
    """Angle grid size that every row's ``angle_index`` refers to."""

    @property
    def height(self) -> int:
        return self.workspace.size_px

    @property
    def width(self) -> int:
        return self.workspace.size_px

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "workspace": asdict(self.workspace),
            "n_angles": self.n_angles,
            "height": self.height,
            "width": self.width,
        }

    @classmethod
    def from_json(cls, data: Any, *, file: Path | str) -> DatasetInfo:
        if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
            raise DatasetError(f"not a {FORMAT_NAME} dataset description", file=file, field="format")
        if data.get("version") != FORMAT_VERSION:
            raise DatasetError(
                f"version {data.get('version')!r}: this code reads version {FORMAT_VERSION}", file=file, field="version"
            )
        try:
            info = cls(workspace=Workspace(**data["workspace"]), n_angles=int(data["n_angles"]))
            AngleGrid(info.n_angles)
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"bad workspace or n_angles: {exc}", file=file, field="workspace/n_angles") from exc
        if (data.get("height"), data.get("width")) != (info.height, info.width):
            raise DatasetError(
                f"height/width {data.get('height')}x{data.get('width')} do not match workspace.size_px "
                f"{info.workspace.size_px}",
                file=file,
                field="height/width",
            )
        return info


def dataset_info(path: Path) -> DatasetInfo:
    """The metadata of the dataset at ``path`` (reads only ``_dataset.json``)."""
    file = Path(path) / INFO_FILE
    try:
        data = json.loads(file.read_text())
    except FileNotFoundError:
        raise DatasetError(f"missing: {Path(path)} is not a dataset directory", file=file) from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"not valid JSON: {exc}", file=file) from exc
    return DatasetInfo.from_json(data, file=file)


def shard_paths(path: Path) -> list[Path]:
    """Published shards of the dataset at ``path``, in order."""
    found = [(int(m.group(1)), p) for p in Path(path).iterdir() if (m := _SHARD_RE.match(p.name))]
    return [p for _, p in sorted(found)]


# -- writing ----------------------------------------------------------------------------------------------


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _shard_table(table: GraspTable, info: DatasetInfo) -> pa.Table:
    n, h, w = table.depth.shape
    depth = np.ascontiguousarray(table.depth, dtype="<f4")
    offsets = pa.array(np.arange(n + 1, dtype=np.int32) * (h * w * 4))
    depth_col = pa.BinaryArray.from_buffers(pa.binary(), n, [None, offsets.buffers()[1], pa.py_buffer(depth)])
    if table.rgb is None:
        rgb_col = pa.nulls(n, pa.binary())
    else:
        rgb = np.ascontiguousarray(table.rgb, dtype=np.uint8)
        offsets = pa.array(np.arange(n + 1, dtype=np.int32) * (h * w * 3))
        rgb_col = pa.BinaryArray.from_buffers(pa.binary(), n, [None, offsets.buffers()[1], pa.py_buffer(rgb)])
    meta = {META_KEY: json.dumps({**info.to_json(), "has_rgb": table.rgb is not None}).encode()}
    return pa.Table.from_arrays(
        [
            pa.array(table.scene_id.tolist(), pa.string()),
            depth_col,
            rgb_col,
            pa.array(table.row, pa.int32()),
            pa.array(table.col, pa.int32()),
            pa.array(table.angle_index, pa.int32()),
            pa.array(np.full(n, info.n_angles, dtype=np.int32)),
            pa.array(table.success, pa.bool_()),
            pa.array(table.source.tolist(), pa.string()),
        ],
        schema=SCHEMA.with_metadata(meta),
    )


def _chunks(attempts: Iterable[Attempt], size: int) -> Iterator[list[Attempt]]:
    it = iter(attempts)
    while chunk := list(islice(it, size)):
        yield chunk


def _shard_has_rgb(path: Path) -> bool:
    meta = pq.read_schema(path).metadata or {}
    return bool(json.loads(meta.get(META_KEY, b"{}")).get("has_rgb", False))


def write_dataset(
    path: Path,
    attempts: Iterable[Attempt],
    *,
    workspace: Workspace,
    n_angles: int,
    shard_size: int = 512,
    append: bool = False,
) -> list[Path]:
    """Write ``attempts`` as new shards of the dataset at ``path``; returns the shards written.

    ``append=False`` needs ``path`` absent or empty; ``append=True`` adds shards to an existing dataset with
    the same workspace and grid (or creates it). Attempts on a grid that divides ``n_angles`` are rescaled
    exactly; any invalid attempt refuses the whole call, naming its position and field, and nothing is published.
    """
    path = Path(path)
    if shard_size < 1:
        raise ValueError(f"write_dataset: shard_size={shard_size}: must be at least 1")
    info = DatasetInfo(workspace=workspace, n_angles=int(n_angles))
    AngleGrid(info.n_angles)
    existing: list[Path] = []
    if path.exists() and any(path.iterdir()):
        if not append:
            raise FileExistsError(f"write_dataset: {path} already holds files; pass append=True to add shards")
        old = dataset_info(path)
        if old != info:
            raise DatasetError(
                f"appending with workspace={workspace}, n_angles={n_angles} to a dataset with "
                f"workspace={old.workspace}, n_angles={old.n_angles}",
                file=path / INFO_FILE,
            )
        existing = shard_paths(path)
    path.mkdir(parents=True, exist_ok=True)
    if not (path / INFO_FILE).exists():
        tmp = path / f".{INFO_FILE}.tmp-{os.getpid()}"
        _fsync_write(tmp, json.dumps(info.to_json(), indent=2).encode())
        os.replace(tmp, path / INFO_FILE)

    has_rgb = _shard_has_rgb(existing[0]) if existing else None
    temps: list[Path] = []
    offset = 0
    try:
        for chunk in _chunks(attempts, shard_size):
            try:
                table = GraspTable.from_attempts(chunk, workspace=workspace, n_angles=info.n_angles, first_index=offset)
            except ValueError as exc:
                raise ValueError(f"write_dataset({path}): {exc}") from exc
            if has_rgb is None:
                has_rgb = table.rgb is not None
            elif has_rgb != (table.rgb is not None):
                raise ValueError(
                    f"write_dataset({path}): attempts from #{offset} {'lack' if has_rgb else 'have'} rgb "
                    f"while the dataset's earlier attempts {'have' if has_rgb else 'lack'} it"
                )
            tmp = path / f".part-tmp-{os.getpid()}-{len(temps):05d}.parquet"
            temps.append(tmp)
            pq.write_table(
                _shard_table(table, info),
                tmp,
                compression="zstd",
                row_group_size=64,
                use_dictionary=["scene_id", "source"],
            )
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            offset += len(chunk)
        return _publish(path, temps)
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)


def _publish(path: Path, temps: list[Path]) -> list[Path]:
    published: list[Path] = []
    existing = shard_paths(path)
    number = int(_SHARD_RE.match(existing[-1].name).group(1)) + 1 if existing else 0
    for tmp in temps:
        while True:
            final = path / f"part-{number:05d}.parquet"
            number += 1
            try:
                os.link(tmp, final)  # fails if the name exists: an existing shard is never replaced
            except FileExistsError:
                continue
            break
        published.append(final)
    dir_fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return published


# -- reading ----------------------------------------------------------------------------------------------
