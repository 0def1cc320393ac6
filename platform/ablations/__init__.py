"""ablations: a platform for sweeps of step functions on Ray, tracked in MLflow, replayed in rerun.

Knows nothing of grasping: a study file names its steps by import path.

From Python (a notebook)::

    import ablations
    outcome = ablations.sweep("experiments/quickstart.yaml", scale="smoke")   # as `ablations sweep`
    table = ablations.runs("quickstart")                                     # a pandas.DataFrame

``ablations.sweep`` is also the module of that name (``from ablations.sweep import run_sweep`` keeps
working): the package makes the module callable as it is imported, so the call works whichever came
first. Nothing heavy is imported until one of them is used.
"""

from __future__ import annotations

import importlib
import sys
import types
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

DISTRIBUTION = "grasping-student"
"""The installed distribution the platform ships in (its version is ``ablations --version``)."""


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as installed

    try:
        return installed(DISTRIBUTION)
    except PackageNotFoundError:  # a checkout on PYTHONPATH, not installed
        return "unknown"


def runs(sweep: str, *, runs_dir: str | Path | None = None, tracking_uri: str | None = None) -> pd.DataFrame:
    """The comparison table of ``sweep`` as a DataFrame, a row per trial (see ``ablations.api.runs``)."""
    from ablations.api import runs as read

    return read(sweep, runs_dir=runs_dir, tracking_uri=tracking_uri)


class _CallableSweep(types.ModuleType):
    """The ``ablations.sweep`` module, callable: ``ablations.sweep(path, ...)`` is ``ablations.api.sweep``."""

    def __call__(self, path: str | Path, **options: Any) -> Any:
        from ablations.api import sweep as run

        return run(path, **options)


class _Package(types.ModuleType):
    def __setattr__(self, name: str, value: Any) -> None:
        # The import system sets each submodule on its package: the sweep module becomes callable here.
        if name == "sweep" and isinstance(value, types.ModuleType) and type(value) is types.ModuleType:
            value.__class__ = _CallableSweep
        super().__setattr__(name, value)


def __getattr__(name: str) -> Any:
    if name == "sweep":  # not imported yet: importing it sets it (callable) on the package
        return importlib.import_module("ablations.sweep")
    if name == "__version__":
        return version()
    raise AttributeError(f"module 'ablations' has no attribute {name!r}")


sys.modules[__name__].__class__ = _Package
