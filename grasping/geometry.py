"""Workspace, pixel <-> metre mapping and the angle grid: the one place these conventions live.

Conventions (shared by sim, real, nets and labels):

* A heightmap is indexed ``[row, col]``; row maps to world x, col to world y (as in the paper's code).
  Pixel ``(r, c)`` covers ``[x_min + r*res, x_min + (r+1)*res) x [y_min + c*res, ...)``; the functions
  below map to and from the pixel *centre* (the released code used the corner; the centre makes the
  round trip exact and the error symmetric).
* ``AngleGrid(n)``: index ``k`` is ``phi = k*pi/n`` over ``[0, pi)``. At ``phi = 0`` the fingers close
  along the image's column axis (horizontally on screen); positive ``phi`` turns counter-clockwise as
  the image is displayed (row axis pointing down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Workspace:
    """A square, axis-aligned top-down workspace in the cell's frame (metres) and its pixel grid."""

    size_px: int
    """Heightmap side in pixels (paper: 338)."""
    x_min_m: float = -0.225
    """World x of the heightmap's top edge (row 0)."""
    y_min_m: float = -0.225
    """World y of the heightmap's left edge (col 0)."""
    side_m: float = 0.45
    """Side length of the square workspace in metres (paper: 0.45)."""
    margin_m: float = 0.06
    """Band along every edge where no grasp is allowed (paper: 0.06)."""

    def __post_init__(self) -> None:
        if self.size_px < 8:
            raise ValueError(f"Workspace.size_px={self.size_px}: must be at least 8")
        if not self.side_m > 0:
            raise ValueError(f"Workspace.side_m={self.side_m}: must be positive")
        if not 0 <= self.margin_m < self.side_m / 2:
            raise ValueError(f"Workspace.margin_m={self.margin_m}: must be in [0, side_m/2)")

    @property
    def res_m_per_px(self) -> float:
        return self.side_m / self.size_px

    @property
    def x_max_m(self) -> float:
        return self.x_min_m + self.side_m

    @property
    def y_max_m(self) -> float:
        return self.y_min_m + self.side_m

    @property
    def centre_m(self) -> tuple[float, float]:
        return (self.x_min_m + self.side_m / 2, self.y_min_m + self.side_m / 2)

    @property
    def margin_px(self) -> int:
        return int(round(self.margin_m / self.res_m_per_px))

    def pixel_to_metre(self, row: float, col: float) -> tuple[float, float]:
        """World (x, y) of the centre of pixel (row, col); works on arrays too."""
        res = self.res_m_per_px
        return (self.x_min_m + (np.asarray(row) + 0.5) * res, self.y_min_m + (np.asarray(col) + 0.5) * res)

    def metre_to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """The pixel (row, col) that contains world point (x, y); may lie outside the image."""
        res = self.res_m_per_px
        return int(math.floor((x - self.x_min_m) / res)), int(math.floor((y - self.y_min_m) / res))

    def contains_pixel(self, row: int, col: int) -> bool:
        return 0 <= row < self.size_px and 0 <= col < self.size_px

    def in_graspable(self, row: int, col: int) -> bool:
        m = self.margin_px
        return m <= row < self.size_px - m and m <= col < self.size_px - m

    def graspable_mask(self) -> np.ndarray:
        """Boolean (H, W) mask of the pixels outside the margins."""
        mask = np.zeros((self.size_px, self.size_px), dtype=bool)
        m = self.margin_px
        mask[m : self.size_px - m, m : self.size_px - m] = True
        return mask


@dataclass(frozen=True)
class AngleGrid:
    """``n`` grasp angles evenly spaced over [0, pi): index k is k*pi/n."""

    n: int
    """Number of angles (paper: 64 for training, 16 at deployment)."""

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"AngleGrid.n={self.n}: must be at least 1")

    def angle(self, k: int) -> float:
        """Angle in radians of index k (k is taken modulo n: k = n is the same grasp as 0)."""
        return (k % self.n) * math.pi / self.n

    def index(self, angle_rad: float) -> int:
        """Nearest grid index of an angle; angles differing by pi are the same grasp."""
        return int(round(angle_rad / math.pi * self.n)) % self.n

    def rescale_from(self, k: int, n_from: int) -> int:
        """Index on this grid of index ``k`` of an ``n_from`` grid (the released loader's rule)."""
        return ((k % n_from) * self.n // n_from) % self.n

    def subgrid(self, n_sub: int) -> list[int]:
        """Indices of this grid that form an ``n_sub`` grid (deployment: every 4th of 64 for 16)."""
        if n_sub < 1 or self.n % n_sub:
            raise ValueError(f"n_sub={n_sub}: must divide the grid size {self.n}")
        step = self.n // n_sub
        return list(range(0, self.n, step))

    def check(self, k: int) -> int:
        """Return k if it is a valid index, otherwise raise naming the allowed range."""
        if not isinstance(k, (int, np.integer)) or not 0 <= int(k) < self.n:
            raise ValueError(f"angle_index={k!r}: must be an integer in [0, {self.n - 1}]")
        return int(k)


def closing_axis_px(angle_rad: float) -> tuple[float, float]:
    """Unit vector (d_row, d_col) along which the fingers close, in image coordinates."""
    return (-math.sin(angle_rad), math.cos(angle_rad))


def gripper_yaw(angle_rad: float) -> float:
    """World yaw of the closing axis, measured from +x towards +y (row -> x, col -> y)."""
    d_row, d_col = closing_axis_px(angle_rad)
    return math.atan2(d_col, d_row)
