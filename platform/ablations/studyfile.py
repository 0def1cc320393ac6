"""Read a study file's YAML safely: bounded in size, nesting and alias expansion, UTF-8 or refused.

A study file comes from anyone (a colleague, a pull request, a booked job of the cell service), and
``yaml.safe_load`` trusts it with the machine: 453 bytes of nested aliases ("billion laughs") expand
ninefold per level, and every later walk of the data (validation, JSON, hashing) pays for the expansion;
a few thousand nested brackets end in a ``RecursionError``; bytes that are not UTF-8 in a
``UnicodeDecodeError``. Here the composer itself counts: every node it builds, an alias counting as
the whole node it names, and the depth it is at, so a bomb is refused at the first alias that would go
past the budget, before anything has been expanded, and deep nesting before the parser recurses.
Problems are ``StudyFileError`` (a line, when there is one, and what is wrong and allowed). The node
tree also tells where a field is (``Locator``: its line) and finds a key written twice, which the data
no longer shows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.events import AliasEvent

Loc = tuple[str | int, ...]
"""A field's path in the document: keys and list indices."""

MAX_BYTES = 1 << 20
"""A study file is a few kB; a megabyte is far past any real one and still parses in seconds."""
MAX_DEPTH = 32
"""Nesting levels (a study's deepest field, a grid value's mapping, is about 6)."""
MAX_VALUES = 50_000
"""Values in the document with every alias expanded: what validation walks, whatever the file's size."""


class StudyFileError(ValueError):
    """The file cannot be read as a study's YAML; ``line`` is 1-based, or None for the whole file."""

    def __init__(self, message: str, *, line: int | None = None) -> None:
        self.line, self.message = line, message
        super().__init__(message)


class _BoundedLoader(yaml.SafeLoader):
    """``SafeLoader`` whose composer keeps to ``MAX_DEPTH`` and ``MAX_VALUES`` as it composes."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.depth = 0
        self.values = 0  # nodes composed so far, an alias counting as every node under what it names
        self.sizes: dict[int, int] = {}  # id(node) -> its expanded size, for the aliases that name it

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        if self.check_event(AliasEvent):
            mark = self.peek_event().start_mark
            node = super().compose_node(parent, index)
            size = self.sizes.get(id(node))
            if size is None:  # the alias names a node it is inside of: the data would contain itself
                raise StudyFileError(
                    "an alias refers to a node that contains it (a recursive structure)", line=mark.line + 1
                )
            self._count(size, mark)
            return node
        mark = self.peek_event().start_mark
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise StudyFileError(
                f"nested deeper than {MAX_DEPTH} levels; a study file is a few levels of mappings and lists",
                line=mark.line + 1,
            )
        before = self.values
        node = super().compose_node(parent, index)
        self.depth -= 1
        self._count(1, mark)
        self.sizes[id(node)] = self.values - before
        return node

    def _count(self, n: int, mark: yaml.Mark) -> None:
        self.values += n
        if self.values > MAX_VALUES:
            raise StudyFileError(
                f"more than {MAX_VALUES} values once its aliases are expanded (an alias bomb?); anchors and "
                "aliases may repeat small blocks only",
                line=mark.line + 1,
            )


def decode_utf8(data: bytes) -> str:
    """The text of ``data`` (a UTF-8 byte-order mark dropped); ``StudyFileError`` naming the first byte
    that is not UTF-8 by its offset, line and column."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line_start = data.rfind(b"\n", 0, e.start) + 1
        line = data.count(b"\n", 0, e.start) + 1
        raise StudyFileError(
            f"not UTF-8: byte 0x{data[e.start]:02x} at byte offset {e.start} (line {line}, column "
            f"{e.start - line_start + 1}); save the study file as UTF-8 text",
            line=line,
        ) from None


def read_text(path: Path) -> str:
    """The study file's text: at most ``MAX_BYTES``, UTF-8; ``OSError`` if it cannot be read at all."""
    with open(path, "rb") as f:
        data = f.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise StudyFileError(f"larger than {MAX_BYTES} bytes; a study file is a few kB of YAML")
    return decode_utf8(data)


def parse_yaml(text: str) -> tuple[yaml.Node | None, Any]:
    """(node tree, data) of one YAML document, within the bounds above; ``StudyFileError`` otherwise."""
    try:
        loader = _BoundedLoader(text)  # the reader checks every character here
    except yaml.reader.ReaderError as e:
        # A control character or the like: PyYAML gives a character position, not a line.
        code = e.character if isinstance(e.character, int) else ord(e.character)
        raise StudyFileError(
            f"not valid YAML: character #x{code:04x} at character {e.position} is not allowed in YAML text",
            line=text.count("\n", 0, e.position) + 1,
        ) from None
    try:
        root = loader.get_single_node()
        return root, (loader.construct_document(root) if root is not None else None)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        what = ", ".join(part for part in (e.context, e.problem) if part)
        raise StudyFileError(f"not valid YAML: {what}", line=mark.line + 1 if mark else None) from None
    except yaml.YAMLError as e:
        raise StudyFileError(f"not valid YAML: {e}") from None
    finally:
        loader.dispose()


def format_loc(loc: Loc) -> str:
    """``('stages', 'teacher', 'grid', 'lf', 1)`` -> ``stages.teacher.grid.lf[1]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


class Locator:
    """Maps a field path to a 1-based line in the YAML file, using the composed node tree."""

    def __init__(self, root: yaml.Node | None) -> None:
        self.root = root

    def line(self, loc: Loc, *, key: bool = False) -> int | None:
        """Line of the value at ``loc`` (of its key if ``key``); for a missing entry, of its owner's key."""
        node = self.root
        if node is None:
            return None
        owner_line = node.start_mark.line + 1
        for i, part in enumerate(loc):
            found: tuple[yaml.Node, yaml.Node] | None = None
            if isinstance(node, yaml.MappingNode):
                found = next(
                    ((k, v) for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == str(part)), None
                )
            elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
                found = (node.value[part], node.value[part])
            if found is None:
                return owner_line
            if key and i == len(loc) - 1:
                return found[0].start_mark.line + 1
            owner_line = found[0].start_mark.line + 1
            node = found[1]
        return node.start_mark.line + 1


def find_duplicate_key(node: yaml.Node | None, loc: Loc = ()) -> tuple[Loc, int] | None:
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for k, v in node.value:
            name = k.value if isinstance(k, yaml.ScalarNode) else str(k)
            if name in seen:
                return (*loc, name), k.start_mark.line + 1
            seen.add(name)
            found = find_duplicate_key(v, (*loc, name))
            if found:
                return found
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            found = find_duplicate_key(v, (*loc, i))
            if found:
                return found
    return None
