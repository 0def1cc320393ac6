"""A top-down orthographic camera that renders the heightmap directly at the workspace's resolution.

Two facts about pybullet's tiny renderer, measured and covered by tests:

* It samples each pixel at the pixel's corner, not its centre; the view is shifted by half a pixel so that
  pixel (r, c) shows exactly the workspace point ``Workspace.pixel_to_metre(r, c)``.
* Its depth buffer is not linear for an orthographic matrix: it is the perspective-style value
  ``d = (1/n' - 1/z) / (1/n' - 1/f')`` with ``n' = P[2,3]/(P[2,2]-1)`` and ``f' = P[2,3]/(P[2,2]+1)``
  read off the projection matrix. The camera inverts exactly that, so heights come out exact.
  (It also clips everything closer than ``n'``: the camera sits high enough that the gripper's home
  pose and a lifted block stay out of view.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from grasping.geometry import Workspace


@dataclass
class Render:
    """One rendered frame, aligned with the workspace's pixel grid."""

    depth_m: np.ndarray
    """float32 (H, W) height above the table."""
    rgb: np.ndarray | None
    """uint8 (H, W, 3)."""
    segmentation: np.ndarray
    """int32 (H, W) body id seen at each pixel (-1 for none)."""


class OrthoCamera:
    """Renders one pybullet client's scene as a heightmap of ``workspace``."""

    def __init__(
        self,
        client: object,
        workspace: Workspace,
        *,
        height_m: float = 1.0,
        depth_range_m: float = 0.6,
        render_rgb: bool = True,
    ) -> None:
        self._client = client
        self.workspace = workspace
        self.height_m = float(height_m)
        self.render_rgb = render_rgb
        half = workspace.side_m / 2
        near, far = self.height_m - depth_range_m, self.height_m + 0.02  # table (z=0) lies inside the range
        ortho = np.array(
            [
                [1 / half, 0, 0, 0],
                [0, 1 / half, 0, 0],
                [0, 0, -2 / (far - near), -(far + near) / (far - near)],
                [0, 0, 0, 1],
            ]
        )
        self._proj = ortho.T.reshape(-1).tolist()  # pybullet wants column-major
        self._near_eff = ortho[2, 3] / (ortho[2, 2] - 1)
        self._far_eff = ortho[2, 3] / (ortho[2, 2] + 1)
        res = workspace.res_m_per_px
        cx, cy = workspace.centre_m
        # half-pixel shift: the renderer samples at (row + 1, col) in pixel units from the window's corner
        ex, ey = cx - 0.5 * res, cy + 0.5 * res
        # image up = -x (row 0 is x_min), so image right = +y (col grows with y)
        self._view = client.computeViewMatrix([ex, ey, self.height_m], [ex, ey, 0.0], [-1.0, 0.0, 0.0])

    @property
    def max_visible_height_m(self) -> float:
        """Anything higher than this is clipped by the renderer."""
        return self.height_m - self._near_eff

    def render(self) -> Render:
        n = self.workspace.size_px
        _, _, rgba, depth, seg = self._client.getCameraImage(
            n, n, self._view, self._proj, renderer=p.ER_TINY_RENDERER, shadow=0
        )
        d = np.asarray(depth, dtype=np.float64).reshape(n, n)
        ne, fe = self._near_eff, self._far_eff
        z = ne * fe / (fe - d * (fe - ne))
        height = np.clip(self.height_m - z, 0.0, None).astype(np.float32)
        rgb = None
        if self.render_rgb:
            rgb = np.asarray(rgba, dtype=np.uint8).reshape(n, n, 4)[:, :, :3].copy()
        return Render(depth_m=height, rgb=rgb, segmentation=np.asarray(seg, dtype=np.int32).reshape(n, n))
