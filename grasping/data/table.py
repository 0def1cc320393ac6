"""GraspTable: a dataset of grasp attempts held in memory as numpy columns.

Arrays are made read-only, so tables derived from one another (``subset``, ``with_labels``, ``select``)
can share the big depth and RGB arrays without copying and without one caller corrupting another's data.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from grasping.data.columns import SOURCES, first_problem, int_column, readonly, str_column
from grasping.geometry import AngleGrid, Workspace
from grasping.types import Attempt


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class GraspTable:
    """Grasp attempts as columns; row ``i`` of every array is attempt ``i``."""

    depth: np.ndarray
    """float32 (N, H, W) heightmaps, metres above the table, never NaN."""
    rgb: np.ndarray | None
    """uint8 (N, H, W, 3) colour heightmaps, or None when the dataset has no colour."""
    row: np.ndarray
    """int64 (N,) grasp pixel rows."""
    col: np.ndarray
    """int64 (N,) grasp pixel columns."""
    angle_index: np.ndarray
    """int64 (N,) grasp angle indices on the ``n_angles`` grid."""
    success: np.ndarray
    """bool (N,) whether the grasp succeeded (for pseudo-labels: the label trained on)."""
    scene_id: np.ndarray
    """object (N,) str: attempts with the same id show the same scene (splits never separate them)."""
    source: np.ndarray
    """object (N,) str, one of ``SOURCES``."""
    workspace: Workspace
    n_angles: int
    """Size of the angle grid that ``angle_index`` refers to."""

    def __post_init__(self) -> None:
        depth = np.asarray(self.depth)
        if depth.ndim != 3 or depth.dtype != np.float32:
            raise ValueError(
                f"GraspTable field 'depth': shape {depth.shape} dtype {depth.dtype}, expected float32 (N, H, W)"
            )
        n, h, w = depth.shape
        if (h, w) != (self.workspace.size_px, self.workspace.size_px):
            raise ValueError(
                f"GraspTable field 'depth': images {h}x{w} do not match workspace.size_px={self.workspace.size_px}"
            )
        AngleGrid(self.n_angles)
        rgb = None if self.rgb is None else np.asarray(self.rgb)
        if rgb is not None and rgb.shape != (n, h, w, 3):
            raise ValueError(f"GraspTable field 'rgb': shape {rgb.shape}, expected {(n, h, w, 3)}")
        success = np.asarray(self.success)
        if success.shape != (n,):
            raise ValueError(f"GraspTable field 'success': shape {success.shape}, expected ({n},)")
        cols = dict(
            depth=depth,
            rgb=rgb,
            row=int_column(self.row, n, "row"),
            col=int_column(self.col, n, "col"),
            angle_index=int_column(self.angle_index, n, "angle_index"),
            success=success,
            scene_id=str_column(self.scene_id, n, "scene_id"),
            source=str_column(self.source, n, "source"),
        )
        problem = first_problem(**cols, height=h, width=w, n_angles=self.n_angles)
        if problem is not None:
            r, field, msg = problem
            raise ValueError(f"GraspTable row {r}, field '{field}': {msg}")
        for name, value in cols.items():
            object.__setattr__(self, name, None if value is None else readonly(value))

    # -- construction ---------------------------------------------------------------------------------

    def _derive(self, **changes: Any) -> GraspTable:
        """A table sharing this one's arrays except ``changes`` (already valid): skips re-validation."""
        new = object.__new__(GraspTable)
        for f in fields(self):
            value = changes.get(f.name, getattr(self, f.name))
            if isinstance(value, np.ndarray):
                value = readonly(value)
            object.__setattr__(new, f.name, value)
        return new

    @classmethod
    def _unchecked(cls, **values: Any) -> GraspTable:
        """A table from columns a caller has already validated (the Parquet reader): no second pass over depth."""
        new = object.__new__(cls)
        for f in fields(cls):
            value = values[f.name]
            object.__setattr__(new, f.name, readonly(value) if isinstance(value, np.ndarray) else value)
        return new

    @classmethod
    def from_attempts(
        cls, attempts: Iterable[Attempt], *, workspace: Workspace, n_angles: int, first_index: int = 0
    ) -> GraspTable:
        """Stack attempts into a table; angle indices on a grid that divides ``n_angles`` are rescaled exactly.

        Errors name the attempt as ``attempt #i`` counting from ``first_index`` (for callers that chunk a stream).
        """
        AngleGrid(n_angles)
        items = list(attempts)
        size = workspace.size_px
        depth = np.zeros((len(items), size, size), dtype=np.float32)
        has_rgb = bool(items) and items[0].rgb is not None
        rgb = np.zeros((len(items), size, size, 3), dtype=np.uint8) if has_rgb else None
        angles = np.zeros(len(items), dtype=np.int64)

        def where(i: int) -> str:
            return f"attempt #{first_index + i} (scene {items[i].scene_id!r})"

        for i, a in enumerate(items):
            if np.shape(a.depth_m) != (size, size):
                raise ValueError(f"{where(i)}, field 'depth_m': shape {np.shape(a.depth_m)}, expected ({size}, {size})")
            depth[i] = a.depth_m
            if not isinstance(a.success, (bool, np.bool_)) and a.success not in (0, 1):
                raise ValueError(f"{where(i)}, field 'success': {a.success!r}, must be a bool")
            if (a.rgb is not None) != has_rgb:
                raise ValueError(
                    f"{where(i)}, field 'rgb': {'missing' if has_rgb else 'present'} while attempt "
                    f"#{first_index}'s is {'present' if has_rgb else 'missing'}; "
                    "a dataset has colour for all attempts or none"
                )
            if rgb is not None:
                if np.shape(a.rgb) != (size, size, 3) or np.asarray(a.rgb).dtype != np.uint8:
                    raise ValueError(
                        f"{where(i)}, field 'rgb': shape {np.shape(a.rgb)} dtype {np.asarray(a.rgb).dtype}, "
                        f"expected uint8 ({size}, {size}, 3)"
                    )
                rgb[i] = a.rgb
            angles[i] = rescale_exact(a.angle_index, n_from=a.n_angles, n_to=n_angles, where=where(i))
        cols = dict(
            depth=depth,
            rgb=rgb,
            row=int_column([a.row for a in items], len(items), "row"),
            col=int_column([a.col for a in items], len(items), "col"),
            angle_index=angles,
            success=np.array([bool(a.success) for a in items], dtype=bool),
            scene_id=np.array([a.scene_id for a in items], dtype=object),
            source=np.array([a.source for a in items], dtype=object),
        )
        problem = first_problem(**cols, height=size, width=size, n_angles=n_angles)
        if problem is not None:
            r, field, msg = problem
            raise ValueError(f"{where(r)}, field '{field}': {msg}")
        return cls._unchecked(**cols, workspace=workspace, n_angles=n_angles)

    @classmethod
    def concat(cls, tables: Sequence[GraspTable]) -> GraspTable:
        """Rows of all ``tables`` in order; they must share workspace, angle grid and presence of colour."""
        if not tables:
            raise ValueError("GraspTable.concat: need at least one table")
        first = tables[0]
        for i, t in enumerate(tables[1:], start=1):
            if t.workspace != first.workspace:
                raise ValueError(
                    f"GraspTable.concat: table #{i} workspace {t.workspace} differs from table #0's {first.workspace}"
                )
            if t.n_angles != first.n_angles:
                raise ValueError(
                    f"GraspTable.concat: table #{i} has n_angles={t.n_angles}, table #0 has {first.n_angles}"
                )
            if (t.rgb is None) != (first.rgb is None):
                raise ValueError(
                    f"GraspTable.concat: table #{i} {'lacks' if t.rgb is None else 'has'} rgb unlike table #0; "
                    "call without_rgb() on the tables first"
                )
        joined = {
            name: np.concatenate([getattr(t, name) for t in tables])
            for name in ("depth", "row", "col", "angle_index", "success", "scene_id", "source")
        }
        rgb = None if first.rgb is None else np.concatenate([t.rgb for t in tables])
        return first._derive(rgb=rgb, **joined)

    def __repr__(self) -> str:
        sources = dict(zip(*np.unique(self.source.astype(str), return_counts=True))) if len(self) else {}
        return (
            f"GraspTable({len(self)} attempts, {len(self.scenes())} scenes, {self.height}x{self.width}, "
            f"n_angles={self.n_angles}, rgb={self.rgb is not None}, success={int(self.success.sum())}, "
            f"sources={ {str(k): int(v) for k, v in sources.items()} })"
        )

    # -- access ---------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    @property
    def height(self) -> int:
        return int(self.depth.shape[1])

    @property
    def width(self) -> int:
        return int(self.depth.shape[2])

    def attempt(self, i: int) -> Attempt:
        """Row ``i`` as an ``Attempt`` (its arrays are read-only views into this table)."""
        i = range(len(self))[i]
        return Attempt(
            scene_id=str(self.scene_id[i]),
            depth_m=self.depth[i],
            row=int(self.row[i]),
            col=int(self.col[i]),
            angle_index=int(self.angle_index[i]),
            n_angles=self.n_angles,
            success=bool(self.success[i]),
            source=str(self.source[i]),
            rgb=None if self.rgb is None else self.rgb[i],
        )

    def __getitem__(self, key: int | slice | np.ndarray | Sequence[int]) -> Attempt | GraspTable:
        if isinstance(key, (int, np.integer)):
            return self.attempt(int(key))
        if isinstance(key, slice):
            return self.subset(np.arange(len(self))[key])
        return self.subset(key)

    def __iter__(self) -> Iterator[Attempt]:
        return (self.attempt(i) for i in range(len(self)))

    def scenes(self) -> np.ndarray:
        """Sorted distinct scene ids."""
        return np.unique(self.scene_id.astype(str))

    # -- derived tables -------------------------------------------------------------------------------

    def subset(self, indices: np.ndarray | Sequence[int]) -> GraspTable:
        """Rows at ``indices`` (integer positions, or a boolean mask of length N), in that order."""
        idx = np.asarray(indices)
        if idx.dtype == np.bool_:
            if idx.shape != (len(self),):
                raise ValueError(f"GraspTable.subset: mask of shape {idx.shape} for {len(self)} rows")
            idx = np.flatnonzero(idx)
        elif idx.size == 0:
            idx = idx.astype(np.int64)
        elif not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"GraspTable.subset: indices must be integers or a boolean mask, got dtype {idx.dtype}")
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"GraspTable.subset: index out of range for {len(self)} rows")
        picked = {
            name: getattr(self, name)[idx]
            for name in ("depth", "row", "col", "angle_index", "success", "scene_id", "source")
        }
        return self._derive(rgb=None if self.rgb is None else self.rgb[idx], **picked)

    def select(
        self,
        *,
        source: str | Sequence[str] | None = None,
        success: bool | None = None,
        scene_ids: Iterable[str] | None = None,
    ) -> GraspTable:
        """Rows whose source is ``source`` (one or several), success equals ``success``, scene is in ``scene_ids``."""
        mask = np.ones(len(self), dtype=bool)
        if source is not None:
            wanted = [source] if isinstance(source, str) else list(source)
            unknown = [s for s in wanted if s not in SOURCES]
            if unknown:
                raise ValueError(f"GraspTable.select: source {unknown[0]!r} is not one of {', '.join(SOURCES)}")
            mask &= np.isin(self.source, np.array(wanted, dtype=object))
        if success is not None:
            mask &= self.success == bool(success)
        if scene_ids is not None:
            mask &= np.isin(self.scene_id, np.array(list(scene_ids), dtype=object))
        return self.subset(mask)

    def without_rgb(self) -> GraspTable:
        return self._derive(rgb=None)

    def with_labels(
        self,
        *,
        rows: Any,
        cols: Any,
        angles: Any,
        success: Any,
        source: str | Sequence[str],
        n_angles: int | None = None,
    ) -> GraspTable:
        """A copy with new grasp labels (pseudo-labels): same scenes and images, new row/col/angle/success/source.

        ``angles`` are on the ``n_angles`` grid (default: this table's), which becomes the copy's grid.
        ``success`` may be one bool for all rows.
        """
        n = len(self)
        grid = self.n_angles if n_angles is None else int(n_angles)
        AngleGrid(grid)
        succ = np.full(n, bool(success)) if np.ndim(success) == 0 else np.asarray(success)
        if succ.shape != (n,):
            raise ValueError(f"GraspTable.with_labels field 'success': shape {succ.shape}, expected ({n},)")
        if succ.dtype != np.bool_:
            if not np.isin(succ, (0, 1)).all():
                raise ValueError("GraspTable.with_labels field 'success': values must be bool or 0/1")
            succ = succ.astype(bool)
        labels = dict(
            row=int_column(rows, n, "row"),
            col=int_column(cols, n, "col"),
            angle_index=int_column(angles, n, "angle_index"),
            success=succ,
            source=str_column(source, n, "source"),
        )
        problem = first_problem(
            depth=None, rgb=None, scene_id=None, **labels, height=self.height, width=self.width, n_angles=grid
        )
        if problem is not None:
            r, field, msg = problem
            raise ValueError(f"GraspTable.with_labels row {r}, field '{field}': {msg}")
        return self._derive(n_angles=grid, **labels)


def concat_tables(tables: Sequence[GraspTable]) -> GraspTable:
    """Same as ``GraspTable.concat``."""
    return GraspTable.concat(tables)


def rescale_exact(k: int, *, n_from: int, n_to: int, where: str) -> int:
    """Index ``k`` of an ``n_from`` grid on the ``n_to`` grid; refuses a rescale that would lose the angle."""
    if not isinstance(k, (int, np.integer)) or not 0 <= int(k) < n_from:
        raise ValueError(f"{where}, field 'angle_index': {k!r} outside the attempt's grid [0, {n_from - 1}]")
    if n_from == n_to:
        return int(k)
    if n_from < 1 or n_to % n_from:
        raise ValueError(
            f"{where}, field 'n_angles': grid {n_from} does not divide the dataset's grid {n_to}; "
            "rescale the attempt explicitly (AngleGrid.rescale_from) before storing it"
        )
    return int(k) * (n_to // n_from)
