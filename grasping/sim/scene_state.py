"""What a simulated scene holds, as plain values: its blocks, a block's record for rebuilding it in another
process (the bank of bin states), a block's pose at one instant, and a snapshot of all of them for
recordings (one triangle mesh).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grasping.sim.blocks import BlockGeometry


@dataclass
class Block:
    """A block in the scene: its body and what it was made of."""

    body: int
    geometry: BlockGeometry
    rgba: tuple[float, float, float, float]
    mass_kg: float
    friction: float
    scale: float = 1.0
    """The block's scale factor (its unit edge is ``block_unit_m * scale``)."""


@dataclass(frozen=True)
class BlockRecord:
    """Everything needed to rebuild one block at rest in another process: what it is and where it lies."""

    block_type: str
    scale: float
    position: tuple[float, float, float]
    """Centre of mass, world frame (metres)."""
    quaternion: tuple[float, float, float, float]
    """Orientation (x, y, z, w)."""
    mass_kg: float
    friction: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class BlockState:
    """Where a block is at one instant (world frame)."""

    body: int
    block_type: str
    position: tuple[float, float, float]
    """Centre of mass."""
    quaternion: tuple[float, float, float, float]
    """Orientation (x, y, z, w)."""
    rotation: np.ndarray
    """(3, 3) rotation matrix of ``quaternion``."""
    rgba: tuple[float, float, float, float]
    geometry: BlockGeometry = field(repr=False)

    def points_world(self, local: np.ndarray) -> np.ndarray:
        """Block-frame points (bounding-box centred) in the world frame."""
        return (np.asarray(local) - np.asarray(self.geometry.com)) @ self.rotation.T + np.asarray(self.position)

    def hull_world(self) -> np.ndarray:
        return self.points_world(self.geometry.hull_points)


@dataclass(frozen=True)
class SceneSnapshot:
    """The blocks at one instant: what a recording draws in 3D."""

    blocks: tuple[BlockState, ...]

    def to_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All blocks as one triangle mesh: vertices (N, 3), triangles (M, 3), vertex colours (N, 4) uint8."""
        verts, tris, cols, base = [], [], [], 0
        for b in self.blocks:
            v = b.points_world(b.geometry.mesh_vertices).astype(np.float32)
            verts.append(v)
            tris.append(b.geometry.mesh_triangles + base)
            cols.append(np.tile((np.asarray(b.rgba) * 255).astype(np.uint8), (len(v), 1)))
            base += len(v)
        if not verts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 4), np.uint8)
        return np.concatenate(verts), np.concatenate(tris), np.concatenate(cols)
