"""The rerun blueprint of an episode recording: heightmap, RGB and affordances side by side above the
3D scene and the success of each pick over time.

The entity paths are those ``grasping.viz.EpisodeRecorder`` logs (read there, not imported: the
layout is the viewer's concern). A blueprint applies to recordings of the same application id, so it
can travel two ways:

- as a ``.rbl`` file opened next to the recording (``rerun EPISODE.rrd LAYOUT.rbl``): what
  ``replay_files`` returns for ``ablations replay`` to pass to the viewer;
- merged into the recording itself (``embed_blueprint``), so that the file opens laid out anywhere.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import rerun.blueprint as rrb

APPLICATION_ID = "grasping-student"
"""``EpisodeRecorder``'s default application id: the blueprint's must match the recording's."""
BLUEPRINT_FILE = "episode-layout.rbl"
DEPTH, RGB, AFFORDANCE = "image/depth", "image/rgb", "image/affordance"
GRASP_LINES, GRASP_CENTRE = "image/depth/grasp", "image/depth/grasp_centre"
WORLD, SUCCESS = "world", "pick/success"
VIEW_NAMES = ("heightmap", "RGB", "affordance", "3D scene", "success over time")


def episode_blueprint() -> rrb.Blueprint:
    """The layout: three 2D views on top (the grasp drawn on each), 3D scene and success below."""
    images = rrb.Horizontal(
        rrb.Spatial2DView(name=VIEW_NAMES[0], origin="image", contents=[DEPTH, f"{DEPTH}/**"]),
        rrb.Spatial2DView(name=VIEW_NAMES[1], origin="image", contents=[RGB, f"{RGB}/**"]),
        # The affordance map carries no grasp of its own: overlay the one drawn on the heightmap.
        rrb.Spatial2DView(name=VIEW_NAMES[2], origin="image", contents=[AFFORDANCE, GRASP_LINES, GRASP_CENTRE]),
    )
    below = rrb.Horizontal(
        rrb.Spatial3DView(name=VIEW_NAMES[3], origin=WORLD),
        rrb.TimeSeriesView(name=VIEW_NAMES[4], origin=SUCCESS),
        column_shares=[3, 2],
    )
    return rrb.Blueprint(rrb.Vertical(images, below, row_shares=[3, 2]), auto_views=False, collapse_panels=False)


def save_blueprint(path: Path, *, application_id: str = APPLICATION_ID) -> Path:
    """Write the layout as a ``.rbl`` file for recordings of ``application_id``; returns the path."""
    path = Path(path)
    if path.suffix != ".rbl":
        raise ValueError(f"save_blueprint: {path} must end in .rbl (the viewer tells blueprints by suffix)")
    path.parent.mkdir(parents=True, exist_ok=True)
    episode_blueprint().save(application_id, str(path))
    return path


def _rerun() -> str:
    from ablations.record import rerun_executable

    return rerun_executable()


def embed_blueprint(rrd: Path, *, out: Path | None = None, application_id: str = APPLICATION_ID) -> Path:
    """Merge the layout into the recording ``rrd`` (in place, or into ``out``); returns the written file.
    Nothing is replaced unless ``rerun rrd merge`` succeeded."""
    rrd = Path(rrd)
    target = Path(out) if out is not None else rrd
    layout = save_blueprint(target.with_name(f".{target.stem}.layout.rbl"), application_id=application_id)
    partial = target.with_name(f".{target.name}.partial")
    try:
        done = subprocess.run([_rerun(), "rrd", "merge", str(rrd), str(layout), "-o", str(partial)],
                              capture_output=True, text=True, check=False)  # fmt: skip
        if done.returncode != 0:
            raise ValueError(f"embed_blueprint: rerun rrd merge of {rrd} failed: {done.stderr.strip() or done.stdout.strip()}")
        os.replace(partial, target)
    finally:
        layout.unlink(missing_ok=True)
        partial.unlink(missing_ok=True)
    return target


def replay_files(rrd: Path, *, application_id: str = APPLICATION_ID) -> list[Path]:
    """What to open in the viewer to see ``rrd`` laid out: the recording and the layout written next to
    it (``[rrd, layout.rbl]``); e.g. ``ViewerLaunch.command[:-1] + replay_files(path)``."""
    rrd = Path(rrd)
    return [rrd, save_blueprint(rrd.parent / BLUEPRINT_FILE, application_id=application_id)]
