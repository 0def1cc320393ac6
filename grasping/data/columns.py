"""The rules of a grasp attempt's columns, shared by the in-memory table and the Parquet reader: the
allowed sources, the first row that breaks a rule (vectorised), and the checked conversion of one
column (strings, integers; arrays made read-only so tables can share them).
"""

from __future__ import annotations

from typing import Any

import numpy as np

SOURCES = ("human", "robot", "teacher")
"""Allowed values of ``source``: who chose the grasp (see ``grasping.types.Attempt``)."""


def first_problem(
    *,
    depth: np.ndarray | None,
    rgb: np.ndarray | None,
    row: np.ndarray,
    col: np.ndarray,
    angle_index: np.ndarray,
    success: np.ndarray,
    scene_id: np.ndarray | None,
    source: np.ndarray,
    height: int,
    width: int,
    n_angles: int,
) -> tuple[int, str, str] | None:
    """The earliest row that breaks a rule, as (row, field, problem), or None when all rows are valid.

    Vectorised: shared by the in-memory table and the Parquet reader (which adds the file name).
    ``depth``/``scene_id`` may be None to skip those (already checked) columns.
    """
    found: list[tuple[int, str, str]] = []

    def first(bad: np.ndarray, field: str, problem: Any) -> None:
        idx = np.flatnonzero(bad)
        if idx.size:
            i = int(idx[0])
            found.append((i, field, problem(i) if callable(problem) else problem))

    if depth is not None:
        first(
            ~np.isfinite(depth).all(axis=(1, 2)),
            "depth",
            "contains NaN or infinite values (holes must be filled before storing)",
        )
    if rgb is not None and rgb.dtype != np.uint8:
        found.append((0, "rgb", f"dtype {rgb.dtype}: must be uint8"))
    first((row < 0) | (row >= height), "row", lambda i: f"{int(row[i])} outside the image rows [0, {height - 1}]")
    first((col < 0) | (col >= width), "col", lambda i: f"{int(col[i])} outside the image columns [0, {width - 1}]")
    first(
        (angle_index < 0) | (angle_index >= n_angles),
        "angle_index",
        lambda i: f"{int(angle_index[i])} outside the angle grid [0, {n_angles - 1}]",
    )
    if success.dtype != np.bool_:
        found.append((0, "success", f"dtype {success.dtype}: must be bool"))
    if scene_id is not None:
        first(
            np.array([not (isinstance(s, str) and s) for s in scene_id], dtype=bool),
            "scene_id",
            lambda i: f"{scene_id[i]!r}: must be a non-empty string",
        )
    first(
        ~np.isin(np.asarray(source, dtype=object), np.array(SOURCES, dtype=object)),
        "source",
        lambda i: f"{source[i]!r}: must be one of {', '.join(SOURCES)}",
    )
    return min(found) if found else None


def readonly(a: np.ndarray) -> np.ndarray:
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def str_column(values: Any, n: int, field: str) -> np.ndarray:
    if isinstance(values, str):
        return np.full(n, values, dtype=object)
    out = np.asarray(list(values), dtype=object)
    if out.shape != (n,):
        raise ValueError(f"GraspTable field '{field}': {out.shape[0] if out.ndim else 1} values for {n} rows")
    return out


def int_column(values: Any, n: int, field: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.shape != (n,):
        raise ValueError(f"GraspTable field '{field}': shape {arr.shape}, expected ({n},)")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(arr == np.round(arr)):
            raise ValueError(f"GraspTable field '{field}': values must be integers, got dtype {arr.dtype}")
    return arr.astype(np.int64)
