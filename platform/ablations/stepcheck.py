"""Which modules a study file may name as steps, decided before any of them is imported.

A step path is code the platform will import and call, and validating a study imports the step's module
(to check its signature), so a study file from someone else must not be able to name any module at all:
``os:system`` or ``builtins:exec`` would pass a name check and run at trial time, and any module's
import side effects run at validation. A step's module must be one of this project's (its source file
lies in the checkout that holds the platform, outside the Python installation and its site-packages:
``grasping``, ``ablations``, ``tests``, ``benchmarks``, ...) or one the study lists in ``step_modules``
(a module, or a package and its submodules). The module's file is found the way ``import`` would find
it, through the import system's finders, without executing it or any package above it.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
from pathlib import Path

# The Python installation: the standard library and every installed distribution live under these.
_PYTHON_DIRS: tuple[Path, ...] = tuple(
    {Path(p).resolve() for p in (sys.prefix, sys.exec_prefix, sys.base_prefix, sys.base_exec_prefix)}
)
_INSTALLED = frozenset({"site-packages", "dist-packages"})


def project_root() -> Path:
    """The checkout that holds the platform: ``<root>/platform/ablations/``."""
    return Path(__file__).resolve().parents[2]


def _is_project_file(origin: Path, root: Path) -> bool:
    if not origin.is_relative_to(root):
        return False
    # A virtualenv inside the checkout is the Python installation, not the project.
    if _INSTALLED.intersection(origin.relative_to(root).parts):
        return False
    return not any(origin.is_relative_to(d) and not root.is_relative_to(d) for d in _PYTHON_DIRS)


def module_origin(name: str) -> tuple[bool, str | None]:
    """(found, source file) of module ``name``, found without importing it or any package above it:
    ``(False, None)`` if no finder knows it, ``(True, None)`` for a module with no file (built in,
    frozen, a namespace package)."""
    parts = name.split(".")
    spec = None
    for i in range(len(parts)):
        full = ".".join(parts[: i + 1])
        module = sys.modules.get(full)
        if module is not None:  # already imported: nothing runs by asking it
            spec = getattr(module, "__spec__", None)
            if spec is None:
                return True, getattr(module, "__file__", None)
            continue
        if i == 0:
            try:
                spec = importlib.util.find_spec(full)  # a top-level name: finders only, no import
            except (ImportError, ValueError):
                return False, None
        else:
            locations = None if spec is None else spec.submodule_search_locations
            if locations is None:  # the part above is not a package
                return False, None
            spec = importlib.machinery.PathFinder.find_spec(full, list(locations))
        if spec is None:
            return False, None
    assert spec is not None
    return True, (spec.origin if spec.has_location else None)


def is_listed(module: str, listed: tuple[str, ...]) -> bool:
    """Whether ``module`` is one of ``listed`` or a submodule of a listed package."""
    return any(module == m or module.startswith(m + ".") for m in listed)


def step_module_problem(module: str, *, listed: tuple[str, ...]) -> str | None:
    """None if a step may come from ``module``, else why not (one line, saying what is allowed)."""
    if is_listed(module, listed):
        return None
    found, origin = module_origin(module)
    if not found:
        # Said here, not by an import: one that found it some other way would run it unchecked.
        return f"cannot import {module!r}: ModuleNotFoundError: no module named {module!r}"
    root = project_root()
    if origin is not None and _is_project_file(Path(origin).resolve(), root):
        return None
    where = f"its file is {origin}" if origin else "it has no source file: built into Python, frozen or a namespace"
    return (
        f"module {module!r} is not this project's ({where}); a step comes from a module of the project "
        f"under {root} (grasping, ablations, tests, ...; not its virtualenv) or from one listed in the "
        "study's step_modules"
    )
