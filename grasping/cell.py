"""The one ``Cell`` interface that both the pybullet cell and the real UR5e cell implement.

An evaluation loop written against ``Cell`` cannot tell which it drives. A cell is a context manager:
``with SimCell(...) as cell: ...`` connects on enter and releases every resource on exit.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from grasping.geometry import Workspace
from grasping.types import Grasp, Observation, PickOutcome


@runtime_checkable
class Cell(Protocol):
    """A grasping cell: capture, pick, reset. Motions are blocking and one at a time."""

    @property
    def workspace(self) -> Workspace: ...

    def __enter__(self) -> Cell: ...

    def __exit__(self, *exc: object) -> None: ...

    def observe(self) -> Observation:
        """Capture RGB-D and return the heightmap observation of the workspace."""
        ...

    def pick(self, grasp: Grasp) -> PickOutcome:
        """Open fully, descend to the 3x3 mean height at the grasp pixel, close, lift; report success."""
        ...

    def reset_scene(self) -> None:
        """Bring a fresh cluttered scene into the workspace (sim: a new random scene)."""
        ...

    def home(self) -> None:
        """Move the arm to its home pose, clear of the camera's view."""
        ...

    def stop(self) -> None:
        """Stop any motion now."""
        ...

    def status(self) -> dict[str, Any]:
        """A cheap, non-blocking status report (connected, faults, picks so far, ...)."""
        ...
