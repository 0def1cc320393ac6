"""Reading the on-disk dataset (``grasping.data.format``): every shard checked against the directory's
facts (format, version, workspace, angle grid, image size) and its rows against the attempt rules, so a
corrupt or foreign shard is refused naming the file, the row and the field; ``iter_row_batches`` streams
a few columns for the labellers without loading the images.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from grasping.data.columns import first_problem
from grasping.data.format import (
    INFO_FILE,
    META_KEY,
    REQUIRED_COLUMNS,
    SCHEMA,
    DatasetError,
    DatasetInfo,
    dataset_info,
    shard_paths,
)
from grasping.data.table import GraspTable


def _images(col: pa.ChunkedArray, *, out: np.ndarray, dtype: str, file: Path, field: str) -> None:
    """Decode a binary image column into ``out`` (n, *shape), naming the first bad row."""
    if not (pa.types.is_binary(col.type) or pa.types.is_large_binary(col.type)):
        raise DatasetError(
            f"type {col.type}: must be binary ({dtype} bytes of shape {out.shape[1:]})", file=file, field=field
        )
    nbytes = int(np.prod(out.shape[1:])) * np.dtype(dtype).itemsize
    start = 0
    for chunk in col.chunks:
        m = len(chunk)
        if chunk.null_count:
            bad = int(np.flatnonzero(chunk.is_null().to_numpy(zero_copy_only=False))[0])
            raise DatasetError("null value", file=file, row=start + bad, field=field)
        width = np.int64 if pa.types.is_large_binary(chunk.type) else np.int32
        offsets = np.frombuffer(chunk.buffers()[1], dtype=width)[chunk.offset : chunk.offset + m + 1].astype(np.int64)
        lengths = np.diff(offsets)
        if (lengths != nbytes).any():
            bad = int(np.flatnonzero(lengths != nbytes)[0])
            raise DatasetError(
                f"{lengths[bad]} bytes: a {out.shape[1:]} {np.dtype(dtype).name} image needs {nbytes}",
                file=file,
                row=start + bad,
                field=field,
            )
        data = np.frombuffer(chunk.buffers()[2], dtype=np.uint8)[offsets[0] : offsets[-1]]
        out[start : start + m] = data.view(dtype).reshape(m, *out.shape[1:])
        start += m


def _null_row(col: pa.ChunkedArray) -> int | None:
    if not col.null_count:
        return None
    return int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])


def _label_values(table: pa.Table, file: Path, info: DatasetInfo) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name in ("row", "col", "angle_index", "n_angles", "success", "scene_id", "source"):
        col = table.column(name)
        if name == "success":
            ok, want = pa.types.is_boolean(col.type), "bool"
        elif name in ("scene_id", "source"):
            ok, want = pa.types.is_string(col.type) or pa.types.is_large_string(col.type), "string"
        else:
            ok, want = pa.types.is_integer(col.type), "an integer"
        if not ok:
            raise DatasetError(f"type {col.type}: must be {want}", file=file, field=name)
        if (bad := _null_row(col)) is not None:
            raise DatasetError("null value", file=file, row=bad, field=name)
        values = col.to_numpy()
        out[name] = np.asarray(values, dtype=object) if name in ("scene_id", "source") else np.asarray(values)
    for name in ("row", "col", "angle_index"):
        out[name] = out[name].astype(np.int64)
    bad_grid = np.flatnonzero(out.pop("n_angles") != info.n_angles)
    if bad_grid.size:
        r = int(bad_grid[0])
        raise DatasetError(f"differs from the dataset's grid {info.n_angles}", file=file, row=r, field="n_angles")
    return out


def _shard_footer(file: Path, info: DatasetInfo) -> tuple[int, bool, list[str]]:
    """(rows, has_rgb, column names) of a shard, after checking its columns and metadata."""
    try:
        meta = pq.ParquetFile(file).metadata
        schema = meta.schema.to_arrow_schema()
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"not a readable Parquet file: {exc}", file=file) from exc
    missing = [c for c in REQUIRED_COLUMNS if c not in schema.names]
    if missing:
        raise DatasetError(f"missing column(s) {', '.join(missing)}", file=file, field=missing[0])
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise DatasetError(f"no '{META_KEY.decode()}' schema metadata", file=file, field="metadata")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"schema metadata is not JSON: {exc}", file=file, field="metadata") from exc
    shard_info = DatasetInfo.from_json(data, file=file)
    if shard_info != info:
        raise DatasetError(
            f"shard metadata {shard_info} differs from {INFO_FILE}'s {info}", file=file, field="metadata"
        )
    has_rgb = bool(data.get("has_rgb", False))
    if has_rgb and "rgb" not in schema.names:
        raise DatasetError("metadata says has_rgb but the column is missing", file=file, field="rgb")
    return meta.num_rows, has_rgb, schema.names


def read_dataset(path: Path, *, load_rgb: bool = True) -> GraspTable:
    """All shards of the dataset at ``path`` as one validated table (``load_rgb=False`` skips colour).

    Images are decoded straight into one preallocated array: peak memory is the table plus one shard.
    """
    path = Path(path)
    info = dataset_info(path)
    files = shard_paths(path)
    footers = [_shard_footer(f, info) for f in files]
    if load_rgb and len({has for _, has, _ in footers}) > 1:
        odd = next(f for f, (_, has, _) in zip(files, footers) if has != footers[0][1])
        raise DatasetError("rgb present in some shards and absent in others", file=odd, field="rgb")
    with_rgb = load_rgb and bool(footers) and footers[0][1]
    total = sum(n for n, _, _ in footers)
    h, w = info.height, info.width
    depth = np.empty((total, h, w), dtype=np.float32)
    rgb = np.empty((total, h, w, 3), dtype=np.uint8) if with_rgb else None
    labels: list[dict[str, np.ndarray]] = []
    start = 0
    for file, (n, _, _) in zip(files, footers):
        table = pq.read_table(file, columns=list(REQUIRED_COLUMNS) + (["rgb"] if with_rgb else []))
        if table.num_rows != n:
            raise DatasetError(f"{table.num_rows} rows read, footer says {n}", file=file)
        _images(table.column("depth"), out=depth[start : start + n], dtype="<f4", file=file, field="depth")
        if rgb is not None:
            _images(table.column("rgb"), out=rgb[start : start + n], dtype="u1", file=file, field="rgb")
        part = _label_values(table, file, info)
        del table
        problem = first_problem(
            depth=depth[start : start + n], rgb=None, **part, height=h, width=w, n_angles=info.n_angles
        )
        if problem is not None:
            r, field, msg = problem
            raise DatasetError(msg, file=file, row=r, field=field)
        labels.append(part)
        start += n
    joined = {
        k: np.concatenate([p[k] for p in labels])
        if labels
        else np.zeros(0, dtype=object if k in ("scene_id", "source") else bool if k == "success" else np.int64)
        for k in ("row", "col", "angle_index", "success", "scene_id", "source")
    }
    return GraspTable._unchecked(depth=depth, rgb=rgb, **joined, workspace=info.workspace, n_angles=info.n_angles)


def iter_row_batches(path: Path, *, columns: list[str], rows_per_batch: int = 64) -> Iterator[dict[str, list[Any]]]:
    """Rows of the dataset at ``path`` as column dicts of at most ``rows_per_batch`` rows, in shard order:
    the same batches, column for column, that ``ray.data.read_parquet(path).iter_batches`` would hand a
    worker, read here without loading the whole dataset."""
    unknown = sorted(set(columns) - {f.name for f in SCHEMA})
    if unknown:
        raise ValueError(f"iter_row_batches: unknown columns {unknown}; allowed: {[f.name for f in SCHEMA]}")
    dataset_info(Path(path))
    for shard in shard_paths(Path(path)):
        for batch in pq.ParquetFile(shard).iter_batches(batch_size=rows_per_batch, columns=columns):
            yield batch.to_pydict()
