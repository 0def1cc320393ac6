"""Episodes as rerun recordings: one ``.rrd`` per episode, one step of the ``pick`` timeline per pick.

Each pick logs the heightmap (a depth image), the RGB image, the chosen grasp drawn on both (the two
finger pads and the closing stroke, green for a success and red for a failure), optionally the policy's
affordance map, the gripper at the executed pose in 3D, the blocks in 3D when the simulator gives its
scene state, the success as a scalar and the running success rate (successes / picks so far). The real
cell has no scene state: everything else still works.

Every file carries its own layout (``grasping.recording_layout.episode_blueprint``, embedded as the
recording's default blueprint) and, once closed, says what it is in its recording properties: model,
episode, picks and successes. The entity paths are those of ``grasping.recording_layout``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Self

import numpy as np
import rerun as rr

from grasping import recording_layout as layout
from grasping.geometry import AngleGrid, Workspace, closing_axis_px
from grasping.types import Grasp, Observation, PickOutcome

STROKE_M = 0.085
PAD_WIDTH_M = 0.022
FINGER_LENGTH_M = 0.05
_GREEN, _RED = (40, 200, 80), (230, 50, 40)
# How the evaluations name their recordings ("teacher episode 3", "student-epoch0003-s001"): the model and
# the episode number, when the caller does not give them.
_NAMED_EPISODE = re.compile(r"^(?P<model>.+?)[\s_-]+(?:episode|epoch)[\s_-]*(?P<episode>\d+)")


def grasp_strips_px(
    grasp: Grasp, workspace: Workspace, *, opening_m: float = STROKE_M, pad_width_m: float = PAD_WIDTH_M
) -> list[np.ndarray]:
    """Line strips in image coordinates (x = col, y = row): the closing stroke and the two finger pads."""
    phi = AngleGrid(grasp.n_angles).angle(grasp.angle_index)
    d_row, d_col = closing_axis_px(phi)
    half = opening_m / 2 / workspace.res_m_per_px
    pad = pad_width_m / 2 / workspace.res_m_per_px
    c = np.array([grasp.col + 0.5, grasp.row + 0.5])
    u = np.array([d_col, d_row])  # (x, y) = (col, row)
    v = np.array([-u[1], u[0]])
    left, right = c - half * u, c + half * u
    return [
        np.stack([left, right]),
        np.stack([left - pad * v, left + pad * v]),
        np.stack([right - pad * v, right + pad * v]),
    ]


def gripper_boxes(pose: tuple[float, float, float, float], *, opening_m: float = STROKE_M) -> dict[str, np.ndarray]:
    """Centres, half sizes and a z rotation of a 2F-85-like gripper (palm and two fingers) at ``pose``."""
    x, y, z, yaw = pose
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    t = 0.008
    centres = [
        np.array([x, y, z + FINGER_LENGTH_M + 0.02]),
        np.array([x, y, z + FINGER_LENGTH_M / 2]) - u * (opening_m / 2 + t / 2),
        np.array([x, y, z + FINGER_LENGTH_M / 2]) + u * (opening_m / 2 + t / 2),
    ]
    halves = [
        np.array([(STROKE_M + 2 * t) / 2, 0.025, 0.02]),
        np.array([t / 2, PAD_WIDTH_M / 2, FINGER_LENGTH_M / 2]),
        np.array([t / 2, PAD_WIDTH_M / 2, FINGER_LENGTH_M / 2]),
    ]
    return {"centres": np.array(centres), "half_sizes": np.array(halves), "yaw": np.array([yaw] * 3)}


def episode_identity(name: str) -> tuple[str | None, int | None]:
    """The model and episode number a recording's name spells (``"teacher episode 3"`` -> teacher, 3),
    else ``(None, None)``."""
    m = _NAMED_EPISODE.match(name)
    return (m["model"], int(m["episode"])) if m else (None, None)


class EpisodeRecorder:
    """Writes one episode to ``path`` (an ``.rrd`` file); use as a context manager or call ``close()``.

    ``model`` and ``episode`` go into the recording's properties (default: read from ``name``, e.g.
    ``"teacher episode 3"``), with the picks and successes counted here."""

    def __init__(
        self,
        path: Path,
        *,
        workspace: Workspace,
        application_id: str = layout.APPLICATION_ID,
        name: str | None = None,
        model: str | None = None,
        episode: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.workspace = workspace
        self.name = name or self.path.stem
        named_model, named_episode = episode_identity(self.name)
        self.model = model if model is not None else named_model
        self.episode = episode if episode is not None else named_episode
        self._rec = rr.RecordingStream(application_id, recording_id=self.name)
        # The layout travels inside the file: it opens laid out in any viewer, MLflow download included.
        self._rec.save(str(self.path), default_blueprint=layout.episode_blueprint())
        self._rec.send_recording_name(self.name)
        self._closed = False
        self.picks = 0
        self.successes = 0
        self._log_static()

    def _log_static(self) -> None:
        ws = self.workspace
        half = ws.side_m / 2
        cx, cy = ws.centre_m
        self._rec.log(
            layout.WORKSPACE,
            rr.Boxes3D(centers=[[cx, cy, 0.0]], half_sizes=[[half, half, 0.0005]], colors=[(120, 120, 120)]),
            static=True,
        )
        m = ws.margin_m
        self._rec.log(
            layout.GRASPABLE,
            rr.Boxes3D(centers=[[cx, cy, 0.0]], half_sizes=[[half - m, half - m, 0.0005]], colors=[(200, 200, 60)]),
            static=True,
        )

    def log_pick(
        self,
        *,
        index: int,
        obs: Observation,
        grasp: Grasp,
        outcome: PickOutcome,
        affordance: np.ndarray | None = None,
        scene: Any | None = None,
    ) -> None:
        """Log one pick; ``scene`` is the simulator's ``SceneSnapshot`` (or anything with ``to_mesh()``)."""
        if self._closed:
            raise RuntimeError(f"EpisodeRecorder {self.path}: already closed")
        rec = self._rec
        rec.set_time(layout.PICK_TIMELINE, sequence=int(index))
        depth = np.asarray(obs.depth_m, dtype=np.float32)
        rec.log(layout.DEPTH, rr.DepthImage(depth, meter=1.0, colormap="turbo"))
        if obs.rgb is not None:
            rec.log(layout.RGB, rr.Image(np.asarray(obs.rgb, dtype=np.uint8)))
        if affordance is not None:
            aff = np.asarray(affordance, dtype=np.float32)
            if aff.shape != depth.shape:
                raise ValueError(f"log_pick affordance shape {aff.shape}: must match the heightmap {depth.shape}")
            rec.log(layout.AFFORDANCE, rr.DepthImage(aff, colormap="viridis"))
        colour = _GREEN if outcome.success else _RED
        strips = grasp_strips_px(grasp, self.workspace)
        label = f"k={grasp.angle_index}/{grasp.n_angles} {'ok' if outcome.success else 'fail'}"
        for target in (layout.GRASP_LINES, layout.RGB_GRASP):
            rec.log(target, rr.LineStrips2D(strips, colors=[colour], radii=[0.6]))
        rec.log(
            layout.GRASP_CENTRE,
            rr.Points2D([[grasp.col + 0.5, grasp.row + 0.5]], colors=[colour], radii=[1.5], labels=[label]),
        )
        boxes = gripper_boxes(outcome.pose)
        rec.log(
            layout.GRIPPER,
            rr.Boxes3D(
                centers=boxes["centres"],
                half_sizes=boxes["half_sizes"],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=a) for a in boxes["yaw"]],
                colors=[colour, (40, 40, 40), (40, 40, 40)],
            ),
        )
        if scene is not None:
            verts, tris, cols = scene.to_mesh()
            if len(verts):
                rec.log(layout.BLOCKS, rr.Mesh3D(vertex_positions=verts, triangle_indices=tris, vertex_colors=cols))
            else:
                rec.log(layout.BLOCKS, rr.Clear(recursive=False))
        self.picks += 1
        self.successes += int(bool(outcome.success))
        rec.log(layout.SUCCESS, rr.Scalars([1.0 if outcome.success else 0.0]))
        rec.log(layout.SUCCESS_RATE, rr.Scalars([self.successes / self.picks]))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            # Written at close, when the counts are final (a recording cut short has no such property).
            identity = {"model": self.model, "episode": self.episode}
            self._rec.send_property(
                layout.EPISODE_PROPERTY,
                rr.AnyValues(
                    **{k: v for k, v in identity.items() if v is not None}, picks=self.picks, successes=self.successes
                ),
            )
            self._rec.flush()
            self._rec.disconnect()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
