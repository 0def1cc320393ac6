"""The simulated two-finger gripper: joint control and the motions of a pick.

Motions between poses in free space are teleports (``resetJointState``): nothing lies on the way, so
stepping the physics there would only cost time. Motions that touch the scene (descend, close, lift)
are stepped with position control under force limits, and each ends early once its joints have
arrived or stalled, which is where most of the speed comes from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from grasping.sim.assets import (
    JOINT_FINGER_LEFT,
    JOINT_FINGER_RIGHT,
    JOINT_X,
    JOINT_Y,
    JOINT_YAW,
    JOINT_Z,
    gripper_path,
)
from grasping.sim.config import SimConfig

_AXES = (JOINT_X, JOINT_Y, JOINT_YAW)
_FINGERS = (JOINT_FINGER_LEFT, JOINT_FINGER_RIGHT)


@dataclass
class MotionResult:
    steps: int
    reached: bool
    """The joints arrived at their target (False: they stalled on contact or ran out of time)."""


class Gripper:
    """One gripper body in one pybullet client."""

    def __init__(self, client: object, config: SimConfig, *, home: tuple[float, float, float]) -> None:
        self._c = client
        self.config = config
        self.home_pose = home
        self.body = client.loadURDF(str(gripper_path(config)), useFixedBase=True)
        self.half_stroke_m = config.stroke_m / 2
        for j in _FINGERS:
            client.changeDynamics(
                self.body, j, lateralFriction=config.finger_friction, spinningFriction=1e-3, frictionAnchor=True
            )
        # the 2F-85's fingers hang on one actuator through a linkage and always move symmetrically: when
        # one finger meets a neighbouring block, the other stops too
        gear = client.createConstraint(
            self.body,
            JOINT_FINGER_LEFT,
            self.body,
            JOINT_FINGER_RIGHT,
            jointType=p.JOINT_GEAR,
            jointAxis=[1, 0, 0],
            parentFramePosition=[0, 0, 0],
            childFramePosition=[0, 0, 0],
        )
        client.changeConstraint(gear, gearRatio=-1, erp=0.2, maxForce=200)
        self._targets = {JOINT_X: home[0], JOINT_Y: home[1], JOINT_Z: home[2], JOINT_YAW: 0.0}
        self.teleport(x=home[0], y=home[1], z=home[2], yaw=0.0, opening=1.0)

    # -- state ---------------------------------------------------------------------------------------
    def joint(self, j: int) -> float:
        return float(self._c.getJointState(self.body, j)[0])

    def tip_height(self) -> float:
        return self.joint(JOINT_Z)

    def opening_m(self) -> float:
        return self.joint(JOINT_FINGER_LEFT) + self.joint(JOINT_FINGER_RIGHT)

    def finger_links(self) -> tuple[int, int]:
        return _FINGERS

    def finger_positions(self) -> np.ndarray:
        """(2, 3) world positions of the left and right finger frames (on the inner face, at the tip)."""
        return np.array([self._c.getLinkState(self.body, j)[4] for j in _FINGERS])

    # -- control -------------------------------------------------------------------------------------
    def _hold(self, joints: tuple[int, ...] = _AXES) -> None:
        for j in joints:
            self._c.setJointMotorControl2(
                self.body, j, p.POSITION_CONTROL, targetPosition=self._targets[j], force=500.0
            )

    def _drive_z(self, target: float, speed: float) -> None:
        self._targets[JOINT_Z] = target
        self._c.setJointMotorControl2(
            self.body,
            JOINT_Z,
            p.POSITION_CONTROL,
            targetPosition=target,
            force=self.config.z_force_n,
            maxVelocity=speed,
        )

    def _drive_fingers(self, half_opening: float, force: float) -> None:
        for j in _FINGERS:
            self._c.setJointMotorControl2(
                self.body,
                j,
                p.POSITION_CONTROL,
                targetPosition=half_opening,
                force=force,
                maxVelocity=self.config.close_speed_m_s,
            )

    def teleport(self, *, x: float, y: float, z: float, yaw: float, opening: float = 1.0) -> None:
        """Put the gripper at a pose with no physics on the way; ``opening`` in [0, 1] of the stroke."""
        q = {JOINT_X: x, JOINT_Y: y, JOINT_Z: z, JOINT_YAW: yaw}
        for j, v in q.items():
            self._c.resetJointState(self.body, j, v)
            self._targets[j] = v
        for j in _FINGERS:
            self._c.resetJointState(self.body, j, opening * self.half_stroke_m)
        self._hold()
        self._drive_z(z, self.config.descend_speed_m_s)
        self._drive_fingers(opening * self.half_stroke_m, self.config.finger_force_n)

    def go_home(self) -> None:
        hx, hy, hz = self.home_pose
        self.teleport(x=hx, y=hy, z=hz, yaw=0.0, opening=1.0)

    def stop(self) -> None:
        """Hold every joint where it is now."""
        for j in (JOINT_X, JOINT_Y, JOINT_Z, JOINT_YAW):
            self._targets[j] = self.joint(j)
        self._hold((JOINT_X, JOINT_Y, JOINT_YAW))
        self._drive_z(self._targets[JOINT_Z], self.config.descend_speed_m_s)
        self._drive_fingers(0.5 * self.opening_m(), self.config.finger_force_n)

    # -- stepped motions ------------------------------------------------------------------------------
    def _run(self, max_steps: int, done, stall_joints: tuple[int, ...], stall_tol: float) -> MotionResult:
        """Step until ``done()``, or the ``stall_joints`` stop moving (8 steps), or ``max_steps``; check every 4."""
        step = self._c.stepSimulation
        last = [self.joint(j) for j in stall_joints]
        quiet = 0
        for i in range(1, max_steps + 1):
            step()
            if i % 4:
                continue
            if done():
                return MotionResult(i, True)
            now = [self.joint(j) for j in stall_joints]
            moved = max(abs(a - b) for a, b in zip(now, last))
            last = now
            quiet = quiet + 1 if moved < stall_tol else 0
            if quiet >= 2:
                return MotionResult(i, False)
        return MotionResult(max_steps, False)

    def descend(self, target_z: float) -> MotionResult:
        speed = self.config.descend_speed_m_s
        dist = max(0.0, self.tip_height() - target_z)
        self._drive_z(target_z, speed)
        max_steps = int((dist / speed + 0.15) / self.config.time_step_s)
        # stalled = moved less than a tenth of the commanded travel over 4 steps
        tol = 0.1 * speed * 4 * self.config.time_step_s
        return self._run(max_steps, lambda: self.tip_height() <= target_z + 2e-3, (JOINT_Z,), tol)

    def close(self) -> MotionResult:
        self._drive_fingers(0.0, self.config.finger_force_n)
        speed = self.config.close_speed_m_s
        max_steps = int((self.half_stroke_m / speed + 0.15) / self.config.time_step_s)
        tol = 0.1 * speed * 4 * self.config.time_step_s
        return self._run(max_steps, lambda: self.opening_m() <= 1e-3, _FINGERS, tol)

    def lift(self, height: float) -> MotionResult:
        speed = self.config.lift_speed_m_s
        target = self.tip_height() + height
        self._drive_z(target, speed)
        max_steps = int((height / speed + 0.2) / self.config.time_step_s)
        tol = 0.1 * speed * 4 * self.config.time_step_s
        return self._run(max_steps, lambda: self.tip_height() >= target - 1e-3, (JOINT_Z,), tol)

    def open(self) -> None:
        self._drive_fingers(self.half_stroke_m, self.config.finger_force_n)
