"""Importers of the paper's released data formats into ``Attempt`` lists.

Formats (facts from the authors' code, see ``../shared/PAPER-NOTES.md`` beside the checkout):

1. Triples per attempt ``t``: ``img_<t>.png`` (RGB), ``depth_<t>.npy`` (H x W heightmap, metres), ``desc_<t>.json``
   with ``grasping_index`` {row, col, angle_index}, ``successful``, ``num_rotations``.
2. Older pickles, one file per attempt (or a list per trajectory): a list of dicts made from their
   ``GraspAttempt`` named tuple: ``heightmap`` a CHW torch tensor (RGB in [0, 1], then depth in metres),
   ``grasping_index`` {angle_index, row, col} (or that named tuple's field order), ``successful``,
   ``num_rotations``, camera matrices as numpy arrays, ... Records without a grasp (the picking loop's
   bin-reset markers: ``grasping_index`` or ``successful`` is None) are skipped.

Angle indices are wrapped (the labelling trackbar could give ``num_rotations``, the same grasp as 0) and
rescaled to the ``n_angles`` grid by the released loader's rule ``k * n_angles // num_rotations``.

Pickles are loaded only through ``grasping.data.safe_pickle.safe_load_pickle`` (data in, never code).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from grasping.data.safe_pickle import safe_load_pickle
from grasping.geometry import AngleGrid
from grasping.types import Attempt


class ImportFormatError(ValueError):
    """A released-format file that does not hold what the format says; names the file and field."""

    def __init__(self, problem: str, *, file: Path | str, field: str | None = None) -> None:
        self.file, self.field, self.problem = str(file), field, problem
        super().__init__(f"{file}{f', field {field!r}' if field else ''}: {problem}")


# -- records -> attempts --------------------------------------------------------------------------------------


def _int_field(value: Any, *, file: Path, field: str) -> int:
    if hasattr(value, "item") and callable(value.item) and np.ndim(value) == 0:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise ImportFormatError(f"{value!r}: must be an integer", file=file, field=field)
    return int(value)


def _label(
    grasping_index: Any, successful: Any, num_rotations: Any, *, shape: tuple[int, int], n_angles: int, file: Path
) -> tuple[int, int, int, bool]:
    """(row, col, angle on the n_angles grid, success) from the released fields, checked."""
    if isinstance(grasping_index, dict):
        missing = [k for k in ("row", "col", "angle_index") if k not in grasping_index]
        if missing:
            raise ImportFormatError(f"missing key(s) {', '.join(missing)}", file=file, field="grasping_index")
        raw = (grasping_index["angle_index"], grasping_index["row"], grasping_index["col"])
    elif isinstance(grasping_index, (list, tuple)) and len(grasping_index) == 3:
        raw = tuple(grasping_index)  # their GraspingIndex named tuple: (angle_index, row, col)
    else:
        raise ImportFormatError(
            f"{grasping_index!r}: expected {{row, col, angle_index}}", file=file, field="grasping_index"
        )
    k = _int_field(raw[0], file=file, field="grasping_index.angle_index")
    row = _int_field(raw[1], file=file, field="grasping_index.row")
    col = _int_field(raw[2], file=file, field="grasping_index.col")
    n_from = _int_field(num_rotations, file=file, field="num_rotations")
    if n_from < 1:
        raise ImportFormatError(f"{n_from}: must be at least 1", file=file, field="num_rotations")
    if not 0 <= k <= n_from:
        raise ImportFormatError(
            f"{k} outside [0, {n_from}] for num_rotations={n_from}", file=file, field="grasping_index.angle_index"
        )
    if not (0 <= row < shape[0] and 0 <= col < shape[1]):
        raise ImportFormatError(
            f"pixel ({row}, {col}) outside the {shape[0]}x{shape[1]} heightmap", file=file, field="grasping_index"
        )
    if isinstance(successful, (np.bool_, np.integer)):
        successful = successful.item()
    if not isinstance(successful, bool) and successful not in (0, 1):
        raise ImportFormatError(f"{successful!r}: must be a bool", file=file, field="successful")
    return row, col, AngleGrid(n_angles).rescale_from(k % n_from, n_from), bool(successful)


def _clean_depth(
    depth: np.ndarray, *, file: Path, field: str, depth_scale: float, fill_nan: float | None
) -> np.ndarray:
    if depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
        raise ImportFormatError(
            f"shape {depth.shape} dtype {depth.dtype}: expected a numeric (H, W) heightmap", file=file, field=field
        )
    depth = depth.astype(np.float32) * np.float32(depth_scale)
    holes = ~np.isfinite(depth)
    if holes.any():
        if fill_nan is None:
            raise ImportFormatError(
                f"{int(holes.sum())} NaN/infinite pixels; pass fill_nan= to fill them", file=file, field=field
            )
        depth[holes] = fill_nan
    return depth


def import_triples(
    folder: Path,
    *,
    n_angles: int = 64,
    source: str = "human",
    scene_prefix: str | None = None,
    load_rgb: bool = True,
    depth_scale: float = 1.0,
    fill_nan: float | None = None,
) -> list[Attempt]:
    """Attempts from ``desc_<t>.json`` + ``depth_<t>.npy`` (+ ``img_<t>.png``) files, sorted by ``t``.

    Scene ids are ``scene_prefix + t`` (default prefix: the folder name and "/"). Files without a
    ``desc_`` partner hold no attempt and are ignored.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ImportFormatError("not a directory", file=folder)
    prefix = f"{folder.name}/" if scene_prefix is None else scene_prefix
    out: list[Attempt] = []
    for desc_path in sorted(folder.glob("desc_*.json")):
        t = desc_path.name[len("desc_") : -len(".json")]
        try:
            desc = json.loads(desc_path.read_text())
        except json.JSONDecodeError as exc:
            raise ImportFormatError(f"not valid JSON: {exc}", file=desc_path) from exc
        if not isinstance(desc, dict):
            raise ImportFormatError("expected a JSON object", file=desc_path)
        for key in ("grasping_index", "successful", "num_rotations"):
            if key not in desc:
                raise ImportFormatError("missing", file=desc_path, field=key)
        depth_path = folder / f"depth_{t}.npy"
        if not depth_path.exists():
            raise ImportFormatError(f"its depth file {depth_path.name} is missing", file=desc_path)
        try:
            raw = np.load(depth_path, allow_pickle=False)
        except ValueError as exc:  # object arrays (pickles) and corrupt headers
            raise ImportFormatError(f"not a plain numeric .npy: {exc}", file=depth_path) from exc
        depth = _clean_depth(raw, file=depth_path, field="depth", depth_scale=depth_scale, fill_nan=fill_nan)
        rgb = None
        if load_rgb:
            rgb = _read_png(folder / f"img_{t}.png", shape=depth.shape)
        row, col, k, ok = _label(
            desc["grasping_index"],
            desc["successful"],
            desc["num_rotations"],
            shape=depth.shape,
            n_angles=n_angles,
            file=desc_path,
        )
        out.append(
            Attempt(
                scene_id=f"{prefix}{t}",
                depth_m=depth,
                row=row,
                col=col,
                angle_index=k,
                n_angles=n_angles,
                success=ok,
                source=source,
                rgb=rgb,
            )
        )
    return out


def _read_png(path: Path, *, shape: tuple[int, ...]) -> np.ndarray:
    if not path.exists():
        raise ImportFormatError("missing (pass load_rgb=False to import depth only)", file=path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFormatError("not a readable image", file=path)
    if img.dtype != np.uint8:
        raise ImportFormatError(f"dtype {img.dtype}: expected an 8-bit image", file=path)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[:2] != tuple(shape):
        raise ImportFormatError(f"size {img.shape[:2]} differs from the depth's {tuple(shape)}", file=path)
    return np.ascontiguousarray(img)


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _record_to_attempt(
    rec: Any,
    *,
    file: Path,
    scene_id: str,
    n_angles: int,
    source: str,
    default_num_rotations: int | None,
    depth_scale: float,
    fill_nan: float | None,
) -> Attempt | None:
    if not isinstance(rec, dict):
        raise ImportFormatError(f"record of type {type(rec).__name__}: expected a dict", file=file)
    if rec.get("grasping_index") is None or rec.get("successful") is None:
        return None
    if rec.get("heightmap") is None:
        raise ImportFormatError("missing", file=file, field="heightmap")
    h = _to_numpy(rec["heightmap"])
    rgb = None
    if h.ndim == 3 and h.shape[0] == 4:
        colour = h[:3].astype(np.float32)
        if colour.min() < -1e-6 or colour.max() > 1 + 1e-6:
            raise ImportFormatError(
                f"RGB channels span [{colour.min():.3g}, {colour.max():.3g}], expected [0, 1] "
                "(was this heightmap normalised?)",
                file=file,
                field="heightmap",
            )
        rgb = np.ascontiguousarray(np.round(np.clip(colour, 0, 1) * 255).astype(np.uint8).transpose(1, 2, 0))
        h = h[3]
    elif h.ndim == 3 and h.shape[0] != 1 or h.ndim not in (2, 3):
        raise ImportFormatError(
            f"shape {h.shape}: expected (4, H, W) RGB+depth, (1, H, W) or (H, W)", file=file, field="heightmap"
        )
    depth = _clean_depth(h, file=file, field="heightmap", depth_scale=depth_scale, fill_nan=fill_nan)
    num_rotations = rec.get("num_rotations") if rec.get("num_rotations") is not None else default_num_rotations
    if num_rotations is None:
        raise ImportFormatError("missing; pass default_num_rotations=", file=file, field="num_rotations")
    row, col, k, ok = _label(
        rec["grasping_index"], rec["successful"], num_rotations, shape=depth.shape, n_angles=n_angles, file=file
    )
    return Attempt(
        scene_id=scene_id,
        depth_m=depth,
        row=row,
        col=col,
        angle_index=k,
        n_angles=n_angles,
        success=ok,
        source=source,
        rgb=rgb,
    )


def import_pickles(
    folder: Path,
    *,
    n_angles: int = 64,
    source: str = "human",
    scene_prefix: str | None = None,
    default_num_rotations: int | None = None,
    patterns: tuple[str, ...] = ("*.pkl", "*.pickle", "*.pt"),
    depth_scale: float = 1.0,
    fill_nan: float | None = None,
) -> list[Attempt]:
    """Attempts from the older per-attempt pickles in ``folder`` (sorted by file name), loaded safely.

    Scene ids are ``scene_prefix + stem`` (``/i`` appended when a file holds several records); default
    prefix: the folder name and "/".
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ImportFormatError("not a directory", file=folder)
    prefix = f"{folder.name}/" if scene_prefix is None else scene_prefix
    files = sorted({p for pattern in patterns for p in folder.glob(pattern)})
    out: list[Attempt] = []
    for file in files:
        content = safe_load_pickle(file)
        records = content if isinstance(content, list) else [content]
        for i, rec in enumerate(records):
            scene = f"{prefix}{file.stem}" if len(records) == 1 else f"{prefix}{file.stem}/{i}"
            attempt = _record_to_attempt(
                rec,
                file=file,
                scene_id=scene,
                n_angles=n_angles,
                source=source,
                default_num_rotations=default_num_rotations,
                depth_scale=depth_scale,
                fill_nan=fill_nan,
            )
            if attempt is not None:
                out.append(attempt)
    return out
