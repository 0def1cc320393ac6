"""A restricted unpickler for the paper's older pickles: data in, never code.

``pickle.load`` calls whatever a file names. ``safe_load_pickle`` admits only plain containers and scalars,
numpy arrays/scalars, and torch tensors: a plainly pickled tensor names ``torch._utils._rebuild_tensor_v2``
and ``torch.storage._load_from_bytes``, whose bytes are a small legacy ``torch.save`` file. The released
``_load_from_bytes`` loads those with ``weights_only=False``, which would run any code hidden in them, so this
module substitutes ``torch.load(..., weights_only=True)``. ``torch.save`` files (zip or legacy) go to
``torch.load`` with ``weights_only=True`` plus numpy's array types. Anything else is refused, naming the file
and the global, before it is called.
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
import re
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

_TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # first object of a non-zip torch.save file


class UnreadablePickleError(ValueError):
    """A file that is not a pickle or torch file at all (truncated, corrupt)."""

    def __init__(self, problem: str, *, file: Path | str) -> None:
        self.file, self.problem = str(file), problem
        super().__init__(f"{file}: {problem}")


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle asked for something outside the allowed set; nothing it named was called."""

    def __init__(self, *, file: Path | str, forbidden: str, detail: str = "") -> None:
        self.file, self.forbidden = str(file), forbidden
        super().__init__(
            f"{file}: refused to unpickle: it needs {forbidden}, which is not allowed (only plain containers, "
            f"scalars, numpy arrays and torch tensors are){': ' + detail if detail else ''}. Nothing was executed."
        )


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    # Protocol-2 pickles spell bytes as _codecs.encode(str, "latin1"); no other codec is needed.
    if encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"_codecs.encode with encoding {encoding!r}: only latin1 is allowed")
    return text.encode("latin1")


def _numpy_core() -> tuple[Any, Any]:
    try:  # numpy >= 2
        from numpy._core import multiarray, numeric
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray, numeric
    return multiarray, numeric


def _allowed_globals(file: Path) -> dict[str, Any]:
    multiarray, numeric = _numpy_core()
    allowed: dict[str, Any] = {
        f"builtins.{t.__name__}": t
        for t in (dict, list, tuple, set, frozenset, bytearray, bytes, str, int, float, complex, bool, slice, range)
    }
    allowed["collections.OrderedDict"] = OrderedDict
    allowed["_codecs.encode"] = _latin1_encode
    allowed["numpy.ndarray"] = np.ndarray
    allowed["numpy.dtype"] = np.dtype
    for mod in ("numpy.core", "numpy._core"):  # numpy 1.x and 2.x spell the module differently
        allowed[f"{mod}.multiarray._reconstruct"] = multiarray._reconstruct
        allowed[f"{mod}.multiarray.scalar"] = multiarray.scalar
        allowed[f"{mod}.numeric._frombuffer"] = numeric._frombuffer

    def rebuild_tensor(
        storage: Any, offset: int, size: tuple, stride: tuple, requires_grad: bool, hooks: Any, *rest: Any
    ) -> Any:
        import torch
        from torch._utils import _rebuild_tensor_v2

        if not isinstance(storage, (torch.TypedStorage, torch.UntypedStorage)):
            raise UnsafePickleError(file=file, forbidden="a tensor built on a non-storage object")
        if hooks:  # hooks are callables run later; a data file has none
            raise UnsafePickleError(file=file, forbidden="tensor backward hooks")
        return _rebuild_tensor_v2(storage, offset, size, stride, requires_grad, OrderedDict(), *rest)

    def load_storage(data: bytes) -> Any:
        return _torch_load(io.BytesIO(data), file=file)

    allowed["torch._utils._rebuild_tensor_v2"] = rebuild_tensor
    allowed["torch.storage._load_from_bytes"] = load_storage
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, stream: Any, *, file: Path) -> None:
        super().__init__(stream)
        self._file = file
        self._allowed = _allowed_globals(file)

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (protocol < 3): map them as the default unpickler would, then look them up.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        key = f"{module}.{name}"
        if key not in self._allowed:
            raise UnsafePickleError(file=self._file, forbidden=f"the global {key}")
        return self._allowed[key]

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(file=self._file, forbidden=f"a persistent id {str(pid)[:60]!r}")


def _numpy_safe_globals() -> list[Any]:
    multiarray, _ = _numpy_core()

    dtype_classes = [c for c in vars(np.dtypes).values() if isinstance(c, type) and issubclass(c, np.dtype)]
    return [np.ndarray, np.dtype, multiarray._reconstruct, multiarray.scalar, *dtype_classes]


def _torch_load(stream: Any, *, file: Path) -> Any:
    """``torch.load`` with ``weights_only=True`` (torch's own allow-list) plus numpy arrays, onto the CPU."""
    import torch

    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            return torch.load(stream, weights_only=True, map_location="cpu")
    except UnsafePickleError:
        raise
    except pickle.UnpicklingError as exc:
        text = str(exc)
        found = re.search(r"unsupported (?:global: )?GLOBAL ([^\s]+)", text, re.I) or re.search(
            r"but got <class '([^']+)'>", text
        )
        # torch wraps the reason in boilerplate paragraphs (first: "weights only load failed", last: docs link).
        paragraphs = [p.strip() for p in text.split("\n\n") if p.strip()]
        raise UnsafePickleError(
            file=file,
            forbidden=f"the global {found.group(1)}" if found else "something torch.load(weights_only=True) refuses",
            detail="" if found else " ".join(paragraphs[1:-1] or paragraphs)[:300],
        ) from None
    except (RuntimeError, EOFError, ValueError, OSError) as exc:
        raise UnreadablePickleError(
            f"not a readable torch file: {type(exc).__name__}: {str(exc)[:200]}", file=file
        ) from exc


def safe_load_pickle(path: Path) -> Any:
    """Load a pickle or ``torch.save`` file, admitting only data (see the module docstring)."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        return _torch_load(path, file=path)
    with open(path, "rb") as f:
        try:
            first = _RestrictedUnpickler(f, file=path).load()
        except UnsafePickleError:
            raise
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
            raise UnreadablePickleError(f"not a readable pickle: {type(exc).__name__}: {exc}", file=path) from exc
    if isinstance(first, int) and first == _TORCH_LEGACY_MAGIC:
        return _torch_load(path, file=path)
    return first
