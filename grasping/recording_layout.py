"""What an episode recording holds and how it is laid out: one definition for the writer and the viewer.

``grasping.viz.EpisodeRecorder`` logs under these entity paths and embeds ``episode_blueprint()`` in
every ``.rrd`` it writes (the recording's default blueprint), so a file opens laid out wherever it goes:
``ablations replay``, ``rerun FILE`` on an ``.rrd`` downloaded from MLflow, or a side-by-side comparison
(which copies this layout once per episode, under each episode's prefix). Nothing else needs this module
to show a recording; it lives here, beside the writer, so that the two cannot drift apart.

Each recording also describes itself in its recording properties (``EPISODE_PROPERTY``): the model, the
episode number, the picks and the successes, which ``ablations replay RUN --list`` reads back.
"""

from __future__ import annotations

import rerun.blueprint as rrb

APPLICATION_ID = "grasping-student"
"""``EpisodeRecorder``'s default application id."""

DEPTH, RGB, AFFORDANCE = "image/depth", "image/rgb", "image/affordance"
GRASP_LINES, GRASP_CENTRE = "image/depth/grasp", "image/depth/grasp_centre"
RGB_GRASP = "image/rgb/grasp"
WORLD, WORKSPACE, GRASPABLE = "world", "world/workspace", "world/graspable"
GRIPPER, BLOCKS = "world/gripper", "world/blocks"
PICK = "pick"
SUCCESS = "pick/success"
"""1.0 for a successful pick, 0.0 for a failure, at each step of the ``pick`` timeline."""
SUCCESS_RATE = "pick/success_rate"
"""Successes / picks so far: the running rate, beside the 0/1 outcome."""
PICK_TIMELINE = "pick"

EPISODE_PROPERTY = "episode"
"""Recording property (``/__properties/episode``) with fields ``model``, ``episode``, ``picks``,
``successes``; the platform's ``ablations.record`` reads this name (it cannot import it from here)."""

VIEW_NAMES = ("heightmap", "RGB", "affordance", "3D scene", "success over time")


def episode_blueprint() -> rrb.Blueprint:
    """The layout: three 2D views on top (the grasp drawn on each), 3D scene and success below.
    A fresh object per call: every view gets its own id, so two recordings never share one."""
    images = rrb.Horizontal(
        rrb.Spatial2DView(name=VIEW_NAMES[0], origin="image", contents=[DEPTH, f"{DEPTH}/**"]),
        rrb.Spatial2DView(name=VIEW_NAMES[1], origin="image", contents=[RGB, f"{RGB}/**"]),
        # The affordance map carries no grasp of its own: overlay the one drawn on the heightmap.
        rrb.Spatial2DView(name=VIEW_NAMES[2], origin="image", contents=[AFFORDANCE, GRASP_LINES, GRASP_CENTRE]),
    )
    below = rrb.Horizontal(
        rrb.Spatial3DView(name=VIEW_NAMES[3], origin=WORLD),
        # Both series: the 0/1 outcome of each pick and the running success rate.
        rrb.TimeSeriesView(name=VIEW_NAMES[4], origin=PICK, contents=[SUCCESS, SUCCESS_RATE]),
        column_shares=[3, 2],
    )
    return rrb.Blueprint(rrb.Vertical(images, below, row_shares=[3, 2]), auto_views=False, collapse_panels=False)
