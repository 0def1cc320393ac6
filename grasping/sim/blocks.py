"""The seven toy-block shapes, their geometry in metres, and how a block becomes a pybullet body.

Shapes are given in block units (one unit = ``block_unit_m * scale``). The paper used eight types and
dropped the triangular prism; these are the other common toy-block shapes. Collision uses pybullet's
native box and cylinder where the shape allows (faster and steadier contacts), a convex hull for the
half cylinder and the hexagonal prism, and a compound of boxes for the (non-convex) arch. Every shape
also has a triangle mesh, used for the renderer and for 3D views in rerun.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BLOCK_TYPES: tuple[str, ...] = ("cube", "cuboid", "plank", "cylinder", "half_cylinder", "arch", "hex_prism")

# bounding-box size of each shape in block units (x, y, z)
_BOX_UNITS: dict[str, tuple[float, float, float]] = {
    "cube": (1.0, 1.0, 1.0),
    "cuboid": (2.0, 1.0, 1.0),
    "plank": (2.4, 1.0, 0.5),
    "cylinder": (1.0, 1.0, 1.0),
    "half_cylinder": (2.0, 1.0, 1.0),
    "arch": (2.0, 1.0, 1.0),
    "hex_prism": (2 / math.sqrt(3), 1.0, 1.0),
}

# contact constants shared by all blocks: enough rolling resistance and spin damping that a cylinder or
# half cylinder comes to rest in a fraction of a second, as a wooden block does, instead of rocking on
ROLLING_FRICTION = 0.002
SPINNING_FRICTION = 0.002
ANGULAR_DAMPING = 0.5

TOY_COLOURS: tuple[tuple[float, float, float], ...] = (
    (0.85, 0.15, 0.12),  # red
    (0.97, 0.80, 0.10),  # yellow
    (0.12, 0.35, 0.80),  # blue
    (0.15, 0.65, 0.25),  # green
    (0.95, 0.50, 0.10),  # orange
    (0.55, 0.25, 0.65),  # purple
    (0.90, 0.88, 0.80),  # natural wood
)


def check_block_type(block_type: str) -> str:
    if block_type not in BLOCK_TYPES:
        raise ValueError(f"block type {block_type!r} is unknown; allowed: {BLOCK_TYPES}")
    return block_type


def mean_volume_units(block_types: tuple[str, ...]) -> float:
    """Mean volume in cubic block units of a block drawn uniformly from ``block_types`` (bounding boxes)."""
    return float(np.mean([np.prod(_BOX_UNITS[check_block_type(t)]) for t in block_types]))


@dataclass(frozen=True)
class Part:
    """One convex piece of a block, in the block's frame (metres)."""

    kind: str
    """``box``, ``cylinder`` (axis z) or ``hull`` (convex hull of ``vertices``)."""
    offset: tuple[float, float, float]
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    height: float = 0.0
    vertices: np.ndarray | None = None


@dataclass(frozen=True)
class BlockGeometry:
    """A block's shape at its scale: parts for collision, a mesh for drawing, points for ground truth."""

    block_type: str
    size_m: tuple[float, float, float]
    """Bounding-box size in the block frame (the frame is centred on the bounding box)."""
    parts: tuple[Part, ...]
    volume_m3: float
    com: tuple[float, float, float]
    """Centre of mass in the block frame."""
    mesh_vertices: np.ndarray
    """(N, 3) float32 vertices, one copy per face so that faces shade flat."""
    mesh_triangles: np.ndarray
    """(M, 3) int32 indices into ``mesh_vertices``."""
    mesh_normals: np.ndarray
    hull_points: np.ndarray
    """(K, 3) points whose convex hull is the block's (the oracle measures widths with them)."""


def _prism_mesh(polygon: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat-shaded mesh of a convex polygon (counter-clockwise, (n, 2) in the x-y plane) extruded in z."""
    n = len(polygon)
    verts, tris, norms = [], [], []

    def face(points: list[np.ndarray], normal: np.ndarray) -> None:
        base = len(verts)
        verts.extend(points)
        norms.extend([normal] * len(points))
        for i in range(1, len(points) - 1):
            tris.append((base, base + i, base + i + 1))

    face([np.array([x, y, z1]) for x, y in polygon], np.array([0.0, 0.0, 1.0]))
    face([np.array([x, y, z0]) for x, y in polygon[::-1]], np.array([0.0, 0.0, -1.0]))
    for i in range(n):
        (xa, ya), (xb, yb) = polygon[i], polygon[(i + 1) % n]
        normal = np.array([yb - ya, -(xb - xa), 0.0])
        normal /= np.linalg.norm(normal)
        face([np.array([xa, ya, z0]), np.array([xb, yb, z0]), np.array([xb, yb, z1]), np.array([xa, ya, z1])], normal)
    return np.array(verts, np.float32), np.array(tris, np.int32), np.array(norms, np.float32)


def _turn_extrusion_to_y(verts: np.ndarray, norms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # (x, y, z) -> (x, -z, y): the polygon's second axis becomes z and the extrusion runs along y
    rot = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)
    return verts @ rot.T, norms @ rot.T


def _box_polygon(hx: float, hy: float) -> np.ndarray:
    return np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])


def _box_part(half: tuple[float, float, float], offset: tuple[float, float, float]) -> tuple[Part, tuple]:
    v, t, n = _prism_mesh(_box_polygon(half[0], half[1]), -half[2], half[2])
    return Part("box", offset, half_extents=half), (v + np.asarray(offset, np.float32), t, n)


def _merge(meshes: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts, tris, norms, base = [], [], [], 0
    for v, t, n in meshes:
        verts.append(v)
        tris.append(t + base)
        norms.append(n)
        base += len(v)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(norms)


def build_geometry(block_type: str, *, unit_m: float, scale: float) -> BlockGeometry:
    """The geometry of one block of ``block_type`` whose unit edge is ``unit_m * scale``."""
    check_block_type(block_type)
    if not (math.isfinite(unit_m) and unit_m > 0 and math.isfinite(scale) and scale > 0):
        raise ValueError(f"build_geometry: unit_m={unit_m!r} and scale={scale!r} must be positive and finite")
    a = unit_m * scale
    sx, sy, sz = (u * a for u in _BOX_UNITS[block_type])
    com = (0.0, 0.0, 0.0)
    if block_type in ("cube", "cuboid", "plank"):
        part, mesh = _box_part((sx / 2, sy / 2, sz / 2), (0.0, 0.0, 0.0))
        parts, meshes, volume = (part,), [mesh], sx * sy * sz
    elif block_type == "cylinder":
        r, n = sx / 2, 24
        ring = np.array([[r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n)] for i in range(n)])
        parts, meshes = (Part("cylinder", (0.0, 0.0, 0.0), radius=r, height=sz),), [_prism_mesh(ring, -sz / 2, sz / 2)]
        volume = math.pi * r * r * sz
    elif block_type == "half_cylinder":
        # round top over a flat base: a half disc of radius sx/2 in the x-z plane, extruded along y
        r, n = sx / 2, 16
        arc = np.array([[r * math.cos(math.pi * i / n), r * math.sin(math.pi * i / n) - sz / 2] for i in range(n + 1)])
        # the polygon lies in (x, z); extrude along y, then turn so that its second axis becomes z
        v, t, nn = _prism_mesh(arc, -sy / 2, sy / 2)
        v, nn = _turn_extrusion_to_y(v, nn)
        hull = np.array([[x, y, z] for x, z in arc for y in (-sy / 2, sy / 2)])
        parts, meshes = (Part("hull", (0.0, 0.0, 0.0), vertices=hull),), [(v, t, nn)]
        volume = math.pi * r * r / 2 * sy
        com = (0.0, 0.0, 4 * r / (3 * math.pi) - sz / 2)
    elif block_type == "hex_prism":
        r = sx / 2  # circumradius: across flats is sy
        hexagon = np.array([[r * math.cos(math.pi / 3 * i), r * math.sin(math.pi / 3 * i)] for i in range(6)])
        v, t, nn = _prism_mesh(hexagon, -sz / 2, sz / 2)
        hull = np.array([[x, y, z] for x, y in hexagon for z in (-sz / 2, sz / 2)])
        parts, meshes = (Part("hull", (0.0, 0.0, 0.0), vertices=hull),), [(v, t, nn)]
        volume = 1.5 * math.sqrt(3) * r * r * sz
    else:  # arch: two pillars under a bar, the opening a quarter of the block's face
        pw, ph = sx / 4, sz / 2
        pieces = [
            _box_part((pw / 2, sy / 2, ph / 2), (-sx / 2 + pw / 2, 0.0, -sz / 2 + ph / 2)),
            _box_part((pw / 2, sy / 2, ph / 2), (sx / 2 - pw / 2, 0.0, -sz / 2 + ph / 2)),
            _box_part((sx / 2, sy / 2, (sz - ph) / 2), (0.0, 0.0, sz / 2 - (sz - ph) / 2)),
        ]
        parts, meshes = tuple(p for p, _ in pieces), [m for _, m in pieces]
        vols = [pw * sy * ph, pw * sy * ph, sx * sy * (sz - ph)]
        volume = sum(vols)
        com = tuple(float(sum(v * p.offset[i] for v, p in zip(vols, parts)) / volume) for i in range(3))
    verts, tris, norms = _merge(meshes)
    corners = np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)])
    hull_points = verts if block_type in ("cylinder", "half_cylinder", "hex_prism") else corners
    return BlockGeometry(
        block_type=block_type,
        size_m=(sx, sy, sz),
        parts=parts,
        volume_m3=float(volume),
        com=tuple(float(c) for c in com),
        mesh_vertices=verts.astype(np.float32),
        mesh_triangles=tris.astype(np.int32),
        mesh_normals=norms.astype(np.float32),
        hull_points=np.unique(np.round(hull_points.astype(np.float64), 9), axis=0),
    )


def create_body(
    client: object,
    geometry: BlockGeometry,
    *,
    position: tuple[float, float, float],
    orientation: tuple[float, float, float, float],
    mass_kg: float,
    friction: float,
    rgba: tuple[float, float, float, float],
) -> int:
    """Add the block to a pybullet client (a ``BulletClient``) and return its body id."""
    import pybullet as p

    col_types, col_args, vis_args = [], [], []
    for part in geometry.parts:
        if part.kind == "box":
            col_types.append(p.GEOM_BOX)
            col_args.append({"halfExtents": list(part.half_extents)})
        elif part.kind == "cylinder":
            col_types.append(p.GEOM_CYLINDER)
            col_args.append({"radius": part.radius, "height": part.height})
        else:
            col_types.append(p.GEOM_MESH)
            col_args.append({"vertices": part.vertices.tolist()})
        vis_args.append(part.offset)
    com = list(geometry.com)
    # shapes are placed relative to the centre of mass, which is the body's frame in pybullet
    if len(col_types) == 1:
        kind, args = col_types[0], col_args[0]
        col = client.createCollisionShape(kind, collisionFramePosition=[-c for c in com], **args)
    else:
        col = client.createCollisionShapeArray(
            shapeTypes=col_types,
            halfExtents=[a.get("halfExtents", [0, 0, 0]) for a in col_args],
            collisionFramePositions=[[o[i] - com[i] for i in range(3)] for o in vis_args],
        )
    vis = client.createVisualShape(
        p.GEOM_MESH,
        vertices=geometry.mesh_vertices.tolist(),
        indices=geometry.mesh_triangles.reshape(-1).tolist(),
        normals=geometry.mesh_normals.tolist(),
        rgbaColor=list(rgba),
        visualFramePosition=[-c for c in com],
    )
    body = client.createMultiBody(
        baseMass=mass_kg,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=list(position),
        baseOrientation=list(orientation),
        # a free block needs no joint tree: maximal coordinates step faster than a one-link multibody
        useMaximalCoordinates=True,
    )
    client.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING)
    client.changeDynamics(
        body,
        -1,
        lateralFriction=friction,
        rollingFriction=ROLLING_FRICTION,
        spinningFriction=SPINNING_FRICTION,
        angularDamping=ANGULAR_DAMPING,
    )
    return body
