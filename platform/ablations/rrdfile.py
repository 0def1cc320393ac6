"""What the platform reads out of an ``.rrd`` file, knowing nothing of what was recorded.

A recording carries its own layout (its default blueprint) and describes itself in its recording
properties; the platform only reads them back:

- ``recording_property``: the fields of one recording property (``/__properties/NAME``), e.g. the
  model, episode, picks and successes an episode recording declares about itself;
- ``side_by_side``: several recordings merged into one, each under its own entity prefix, on their
  shared timelines, laid out as each recording lays itself out, the copies side by side.

Both go through rerun's chunk API (``rerun.chunk.RrdReader``) and its public blueprint classes.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.components import ContainerKind
from rerun.chunk import Chunk, RrdReader

_CONTROL = "rerun.controls.RowId"
_PROPERTIES = "/__properties"


def _reader(path: Path) -> RrdReader:
    try:
        reader = RrdReader(path)
    except (RuntimeError, ValueError) as e:  # not an RRD file (RuntimeError), no such file (ValueError)
        raise ValueError(f"{path} is not a readable rerun recording: {e}") from None
    if not reader.recordings():
        raise ValueError(f"{path} holds no recording (a blueprint file?)")
    return reader


def _unwrap(value: Any) -> Any:
    """A component cell is a list of values; a one-value list is that value."""
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def _last_rows(chunks: Sequence[Chunk]) -> dict[str, dict[str, Any]]:
    """Per entity path, its latest values of each component (later chunks override earlier ones)."""
    rows: dict[str, dict[str, Any]] = {}
    for chunk in chunks:
        for row in chunk.to_record_batch().to_pylist():
            fields = rows.setdefault(chunk.entity_path, {})
            fields.update({k: v for k, v in row.items() if k != _CONTROL and v is not None})
    return rows


def recording_property(path: Path, *, name: str) -> dict[str, Any]:
    """The fields of the recording property ``name`` of the ``.rrd`` at ``path`` (``{}`` if it has none)."""
    entity = f"{_PROPERTIES}/{name}"
    stream = _reader(Path(path)).stream().filter(content=entity, is_static=True)
    fields = _last_rows(stream.to_chunks()).get(entity, {})
    return {k: _unwrap(v) for k, v in fields.items() if k not in ("log_time", "log_tick")}


def entity_prefix(label: str) -> str:
    """``label`` as one entity path part: rerun needs other characters than word ones, '-' and '.' escaped."""
    return "/" + (re.sub(r"[^\w.-]+", "_", label).strip("_") or "_")


def _under(prefix: str, path: str) -> str:
    return prefix if path.strip("/") == "" else f"{prefix}/{path.lstrip('/')}"


def _query_under(prefix: str, query: str) -> str:
    """One line of a view's contents (``[+|-] PATH``) moved under ``prefix``; ``$origin`` ones move with it."""
    sign, _, rest = query.strip().rpartition(" ")
    if rest.startswith("$origin"):
        return query
    return f"{sign} {_under(prefix, rest)}".strip()


class _Layout:
    """One recording's blueprint, read back from its blueprint store and rebuilt under an entity prefix."""

    def __init__(self, rows: dict[str, dict[str, Any]]) -> None:
        self.rows = rows
        root = rows.get("/viewport", {}).get("ViewportBlueprint:root_container")
        self.root = None if root is None else f"/container/{uuid.UUID(bytes=bytes(_unwrap(root)))}"

    def rebuilt(self, *, prefix: str, label: str) -> rrb.Container | None:
        if self.root is None or self.root not in self.rows:
            return None
        return self._node(self.root, prefix=prefix, label=label)

    def _node(self, path: str, *, prefix: str, label: str) -> rrb.Container | rrb.View:
        row = {k.split(":", 1)[-1]: _unwrap(v) for k, v in self.rows[path].items()}
        name = row.get("display_name")
        if path.startswith("/view/"):
            contents = self.rows.get(f"{path}/ViewContents", {}).get("ViewContents:query") or ["$origin/**"]
            return rrb.View(
                class_identifier=row["class_identifier"],
                origin=_under(prefix, row.get("space_origin", "/")),
                contents=[_query_under(prefix, q) for q in contents],
                name=f"{label}: {name}" if name else label,
                visible=row.get("visible"),
            )
        children = row.get("contents") or []
        return rrb.Container(
            *[
                self._node("/" + c.lstrip("/"), prefix=prefix, label=label)
                for c in ([children] if isinstance(children, str) else children)
                if "/" + c.lstrip("/") in self.rows
            ],
            kind=ContainerKind(int(row["container_kind"])),
            column_shares=_shares(row.get("col_shares")),
            row_shares=_shares(row.get("row_shares")),
            grid_columns=row.get("grid_columns"),
            name=name if path != self.root else label,
            visible=row.get("visible"),
        )


def _shares(value: Any) -> list[float] | None:
    if value is None:
        return None
    return [float(v) for v in (value if isinstance(value, list) else [value])]


def _layout(reader: RrdReader) -> _Layout | None:
    blueprints = reader.blueprints()
    if not blueprints:
        return None
    return _Layout(_last_rows(reader.stream(store=blueprints[-1]).to_chunks()))


def side_by_side(sides: Sequence[tuple[str, Path]], *, out: Path, recording_id: str | None = None) -> Path:
    """Merge the recordings ``sides`` (``(label, path)``, two or more) into the one recording ``out``:
    each one's entities under ``/LABEL``, on the timelines they share (the same pick steps line up), laid
    out with each recording's own blueprint side by side (the viewer's automatic layout if one has none).
    Returns ``out``. Recording properties are not copied: they describe one recording, not the merge."""
    if len(sides) < 2:
        raise ValueError(f"side_by_side: {len(sides)} recording(s); comparing needs two or more")
    prefixes = [entity_prefix(label) for label, _ in sides]
    if len(set(prefixes)) != len(prefixes):
        raise ValueError(f"side_by_side: labels {[label for label, _ in sides]} must differ ({prefixes})")
    readers = [_reader(Path(p)) for _, p in sides]
    app = readers[0].recordings()[0].application_id
    columns = [
        layout.rebuilt(prefix=prefix, label=label) if (layout := _layout(reader)) else None
        for reader, prefix, (label, _) in zip(readers, prefixes, sides)
    ]
    if all(c is not None for c in columns):
        blueprint = rrb.Blueprint(rrb.Horizontal(*columns), auto_views=False, collapse_panels=False)
    else:
        blueprint = rrb.Blueprint(auto_views=True)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    # An application id of its own: the viewer keeps one active layout per application, and this one
    # must not replace the single-episode layout of the recordings it was made from.
    rec = rr.RecordingStream(
        f"{app}-side-by-side", recording_id=recording_id or " | ".join(label for label, _ in sides)
    )
    try:
        rec.save(str(partial), default_blueprint=blueprint)
        rec.send_recording_name(" | ".join(label for label, _ in sides))
        for reader, prefix in zip(readers, prefixes):
            data = reader.stream().drop(content=f"{_PROPERTIES}/**")
            rr.send_chunks(data.map(lambda c, p=prefix: c.with_entity_path(_under(p, c.entity_path))), recording=rec)
        rec.flush()
        rec.disconnect()
        partial.replace(out)
    finally:
        partial.unlink(missing_ok=True)
    return out
