"""Lazy imports of the optional robot drivers (the ``real`` extra).

Nothing in ``grasping`` imports ``rtde_control``, ``rtde_receive`` or ``pyrealsense2`` at module level:
a policy, a study or a test imports ``grasping.real`` on a laptop that has none of them. The drivers
are imported here, inside the constructors that talk to hardware, with one clear error when missing.
"""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL_HINT = "pip install 'grasping-student[real]'"


class MissingDriverError(ImportError):
    """A robot driver of the ``real`` extra is not installed."""


def import_driver(module: str, *, package: str, purpose: str) -> ModuleType:
    """Import ``module`` (from pip ``package``) or raise naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDriverError(
            f"{purpose} needs the Python module {module!r} (pip package {package!r}), which is not installed; "
            f"install the robot drivers with: {INSTALL_HINT}"
        ) from exc
