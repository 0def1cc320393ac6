"""One simulated world: its own pybullet client, its own random generator, the scene and its ground truth.

Nothing here is global, so one process can host several worlds. A scene is a pure function of
``(seed, scene_index)``: its generator is derived from both, and pybullet is reset to a fresh state
before each scene, so a scene and every pick on it replay exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from grasping.sim.assets import bin_path
from grasping.sim.blocks import TOY_COLOURS, build_geometry, check_block_type, create_body
from grasping.sim.bullet import new_client
from grasping.sim.camera import OrthoCamera, Render
from grasping.sim.config import BIN_CLEARANCE_M, SimConfig
from grasping.sim.gripper import Gripper
from grasping.sim.scene_state import Block, BlockRecord, BlockState, SceneSnapshot

_SETTLE_CHECK_EVERY = 8
_MAX_PLACE_HEIGHT_M = 0.5


def _finite_in(v: object, lo: float, hi: float) -> bool:
    return (
        isinstance(v, (int, float, np.number))
        and not isinstance(v, bool)
        and math.isfinite(float(v))
        and lo <= float(v) <= hi
    )


def _random_quaternion(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)


class SimWorld:
    """A pybullet world with a table, a bin, the gripper and a scene of toy blocks."""

    def __init__(self, config: SimConfig, *, seed: int) -> None:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"SimWorld seed={seed!r}: must be a non-negative integer")
        self.config = config
        self.seed = int(seed)
        self.workspace = config.workspace
        self.client = new_client()
        self.rng = np.random.default_rng(self.seed)
        self.blocks: dict[int, Block] = {}
        self.output_box: list[Block] = []
        """Blocks picked out of the bin, in order."""
        self.scene_index = -1
        self.gripper: Gripper | None = None
        self.camera: OrthoCamera | None = None
        self._frozen: list[int] = []
        self._closed = False
        self.version = 0
        """Bumped by every change to the scene, so that a cached render can tell whether it is stale."""

    # -- scene -----------------------------------------------------------------------------------------
    def _build_static(self) -> None:
        c, cfg = self.client, self.config
        c.resetSimulation()
        self._frozen = []
        self.version += 1
        c.setGravity(0, 0, -9.81)
        c.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step_s, numSolverIterations=cfg.solver_iterations, deterministicOverlappingPairs=1
        )
        half = cfg.workspace_m / 2 + 0.1
        table = c.createMultiBody(
            0,
            c.createCollisionShape(p.GEOM_PLANE),
            c.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[half, half, 0.005],
                visualFramePosition=[0, 0, -0.005],
                rgbaColor=[0.42, 0.40, 0.38, 1],
            ),
        )
        c.changeDynamics(table, -1, lateralFriction=0.6)
        c.loadURDF(str(bin_path(cfg)), useFixedBase=True)
        home = (self.workspace.x_max_m + 0.3, 0.0, 0.3)  # outside the camera's view
        self.gripper = Gripper(c, cfg, home=home)
        self.camera = OrthoCamera(c, self.workspace, height_m=cfg.camera_height_m, render_rgb=cfg.render_rgb)

    def reset_scene(self, scene_index: int | None = None) -> int:
        """Build scene ``scene_index`` (default: the next one) and let it settle; return the steps taken."""
        self._check_open()
        index = self.scene_index + 1 if scene_index is None else int(scene_index)
        if index < 0:
            raise ValueError(f"scene_index={scene_index!r}: must be a non-negative integer")
        self._build_static()
        self.blocks, self.output_box, self.scene_index = {}, [], index
        rng = np.random.default_rng([self.seed, index])
        self._spawn(rng)
        return self.settle(self.config.settle_max_s)

    def _spawn(self, rng: np.random.Generator) -> None:
        """Stack the blocks in the air over random points of the drop square, then let them fall together.

        Each block goes just above every block already placed within reach of it (by bounding spheres), so
        none starts inside another, and the heap that lands is a cluttered pile, not a tidy layer.
        """
        cfg = self.config
        half = cfg.drop_spread_m / 2
        placed: list[tuple[float, float, float, float]] = []  # x, y, z, radius
        for _ in range(cfg.n_blocks):
            block_type = cfg.block_types[int(rng.integers(len(cfg.block_types)))]
            scale = float(rng.uniform(*cfg.block_scale))
            geom = build_geometry(block_type, unit_m=cfg.block_unit_m, scale=scale)
            radius = float(np.linalg.norm(geom.hull_points - np.asarray(geom.com), axis=1).max())
            x, y = (float(v) for v in rng.uniform(-half, half, size=2))
            z = radius + cfg.drop_gap_m
            for px, py, pz, pr in placed:
                if (px - x) ** 2 + (py - y) ** 2 < (pr + radius) ** 2:
                    z = max(z, pz + pr + radius + cfg.drop_gap_m)
            placed.append((x, y, z, radius))
            density = float(rng.uniform(*cfg.block_density_kg_m3))
            friction = float(rng.uniform(*cfg.block_friction))
            rgba = (*TOY_COLOURS[int(rng.integers(len(TOY_COLOURS)))], 1.0)
            mass = density * geom.volume_m3
            body = create_body(
                self.client,
                geom,
                position=(x, y, z),
                orientation=_random_quaternion(rng),
                mass_kg=mass,
                friction=friction,
                rgba=rgba,
            )
            self.blocks[body] = Block(body, geom, rgba, mass, friction, scale)

    def add_block(
        self,
        block_type: str,
        *,
        position: tuple[float, float, float],
        yaw: float = 0.0,
        scale: float = 1.0,
        friction: float = 0.6,
        density_kg_m3: float = 600.0,
        rgba: tuple[float, float, float, float] = (0.85, 0.15, 0.12, 1.0),
    ) -> int:
        """Place one block by hand (tests and demos); ``position`` is its bounding-box centre."""
        self._check_open()
        check_block_type(block_type)
        inner = self.config.workspace_m / 2 + BIN_CLEARANCE_M
        ranges = {"x": (-inner, inner), "y": (-inner, inner), "z": (0.0, _MAX_PLACE_HEIGHT_M)}
        if not isinstance(position, (tuple, list)) or len(position) != 3:
            raise ValueError(f"add_block position={position!r}: must be an (x, y, z) tuple in metres")
        for (axis, (lo, hi)), v in zip(ranges.items(), position):
            if not _finite_in(v, lo, hi):
                raise ValueError(
                    f"add_block position {axis}={v!r}: must be a finite number in [{lo:.3f}, {hi:.3f}] (inside the bin)"
                )
        for name, v, lo, hi in (
            ("yaw", yaw, -100.0, 100.0),
            ("scale", scale, 0.2, 5.0),
            ("friction", friction, 0.0, 3.0),
            ("density_kg_m3", density_kg_m3, 10.0, 20000.0),
        ):
            if not _finite_in(v, lo, hi):
                raise ValueError(f"add_block {name}={v!r}: must be a finite number in [{lo}, {hi}]")
        geom = build_geometry(block_type, unit_m=self.config.block_unit_m, scale=scale)
        quat = tuple(self.client.getQuaternionFromEuler([0.0, 0.0, yaw]))
        rot = np.array(self.client.getMatrixFromQuaternion(quat)).reshape(3, 3)
        com = np.asarray(position) + rot @ np.asarray(geom.com)
        mass = density_kg_m3 * geom.volume_m3
        body = create_body(
            self.client, geom, position=tuple(com), orientation=quat, mass_kg=mass, friction=friction, rgba=rgba
        )
        self.blocks[body] = Block(body, geom, rgba, mass, friction, scale)
        self.version += 1
        return body

    def capture(self) -> tuple[BlockRecord, ...]:
        """The blocks as they lie now, in body order: ``restore`` rebuilds exactly this state."""
        out = []
        for body in sorted(self.blocks):
            blk = self.blocks[body]
            pos, quat = self.client.getBasePositionAndOrientation(body)
            out.append(
                BlockRecord(
                    blk.geometry.block_type,
                    blk.scale,
                    tuple(float(v) for v in pos),
                    tuple(float(v) for v in quat),
                    blk.mass_kg,
                    blk.friction,
                    blk.rgba,
                )
            )
        return tuple(out)

    def restore(self, records: tuple[BlockRecord, ...] | list[BlockRecord], *, scene_index: int = 0) -> None:
        """A fresh world holding exactly ``records`` (from ``capture``, maybe in another process), asleep
        as after a pick's settling. Not stepped: the heightmap is the captured one.

        The world is rebuilt from nothing (``resetSimulation``), so the state and every pick on it replay
        the same in any process, whatever this world held before."""
        self._check_open()
        self._build_static()
        self.blocks, self.output_box, self.scene_index = {}, [], int(scene_index)
        for rec in records:
            geom = build_geometry(check_block_type(rec.block_type), unit_m=self.config.block_unit_m, scale=rec.scale)
            body = create_body(
                self.client,
                geom,
                position=rec.position,
                orientation=rec.quaternion,
                mass_kg=rec.mass_kg,
                friction=rec.friction,
                rgba=rec.rgba,
            )
            self.blocks[body] = Block(body, geom, rec.rgba, rec.mass_kg, rec.friction, rec.scale)
        self.set_sleeping(True)

    def clear_blocks(self) -> None:
        """Remove every block (an empty bin), keeping the static world."""
        for body in list(self.blocks):
            self.client.removeBody(body)
        self.blocks = {}
        self.version += 1

    def empty_scene(self, scene_index: int | None = None) -> None:
        """A fresh world with no blocks (for placing blocks by hand)."""
        self._check_open()
        self._build_static()
        self.blocks, self.output_box = {}, []
        self.scene_index = self.scene_index + 1 if scene_index is None else int(scene_index)

    # -- physics ---------------------------------------------------------------------------------------
    def max_block_speed(self) -> float:
        """Largest linear speed of any block, counting spin as the speed of a point 2 cm from the centre."""
        fastest = 0.0
        for body in self.blocks:
            lin, ang = self.client.getBaseVelocity(body)
            fastest = max(
                fastest,
                math.sqrt(lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2),
                0.02 * math.sqrt(ang[0] ** 2 + ang[1] ** 2 + ang[2] ** 2),
            )
        return fastest

    def settle(self, max_s: float) -> int:
        """Step until every block is at rest or ``max_s`` of simulated time passed; return the steps.

        Every block is woken first (a pick may have taken away a block that others leaned on) and put to
        sleep at the end: a sleeping block costs nothing per step until something touches it, which is
        what keeps a 50-block scene cheap while the gripper works on one corner of it.
        """
        max_steps = int(round(max_s / self.config.time_step_s))
        self.version += 1
        self.release()
        self.client.setPhysicsEngineParameter(numSolverIterations=self.config.settle_solver_iterations)
        self.set_sleeping(False)
        step = self.client.stepSimulation
        done = 0
        while done < max_steps:
            n = min(_SETTLE_CHECK_EVERY, max_steps - done)
            for _ in range(n):
                step()
            done += n
            if self.max_block_speed() < self.config.settle_speed_m_s:
                break
        self.set_sleeping(True)
        return done

    def freeze_outside(self, x: float, y: float, radius: float) -> int:
        """Make every block farther than ``radius`` from (x, y) static until ``release()``; return how many."""
        for body in self.blocks:
            lo, hi = self.client.getAABB(body)
            dx = max(lo[0] - x, 0.0, x - hi[0])
            dy = max(lo[1] - y, 0.0, y - hi[1])
            if dx * dx + dy * dy > radius * radius:
                self.client.changeDynamics(body, -1, mass=0.0)
                self._frozen.append(body)
        return len(self._frozen)

    def release(self) -> None:
        """Give frozen blocks their mass back (pybullet recomputes the same inertia from the shape)."""
        for body in self._frozen:
            if body in self.blocks:
                self.client.changeDynamics(body, -1, mass=self.blocks[body].mass_kg)
        self._frozen = []

    def set_sleeping(self, asleep: bool) -> None:
        state = p.ACTIVATION_STATE_SLEEP if asleep else p.ACTIVATION_STATE_WAKE_UP
        for body in self.blocks:
            self.client.changeDynamics(body, -1, activationState=state)

    # -- ground truth ----------------------------------------------------------------------------------
    def block_state(self, body: int) -> BlockState:
        blk = self.blocks[body]
        pos, quat = self.client.getBasePositionAndOrientation(body)
        rot = np.array(self.client.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return BlockState(body, blk.geometry.block_type, tuple(pos), tuple(quat), rot, blk.rgba, blk.geometry)

    def snapshot(self) -> SceneSnapshot:
        return SceneSnapshot(tuple(self.block_state(b) for b in self.blocks))

    def block_bottom_z(self, body: int) -> float:
        return float(self.client.getAABB(body)[0][2])

    def max_height_near(self, x: float, y: float, radius: float) -> float:
        """Highest block point (by AABB) within ``radius`` of (x, y) in the plane; 0 when none."""
        top = 0.0
        for body in self.blocks:
            lo, hi = self.client.getAABB(body)
            dx = max(lo[0] - x, 0.0, x - hi[0])
            dy = max(lo[1] - y, 0.0, y - hi[1])
            if dx * dx + dy * dy <= radius * radius:
                top = max(top, hi[2])
        return top

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps."""
        for _ in range(n):
            self.client.stepSimulation()
        self.version += 1

    def set_solver_iterations(self, n: int) -> None:
        self.client.setPhysicsEngineParameter(numSolverIterations=n)

    def remove_block(self, body: int) -> None:
        """Take a block out of the bin into the output box."""
        self.client.removeBody(body)
        self.output_box.append(self.blocks.pop(body))
        self.version += 1

    def render(self) -> Render:
        self._check_open()
        if self.camera is None:
            raise RuntimeError("SimWorld.render: no scene yet; call reset_scene() or empty_scene() first")
        return self.camera.render()

    # -- lifecycle -------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("SimWorld is closed")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.client.disconnect()
