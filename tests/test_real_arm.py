"""UR5e wrapper: targets outside the limits are refused before anything is sent; faults become CellFault.

``RecordingRTDE`` stands in for the two ur-rtde interface objects, exactly where the real library would
be (the robot we cannot have here): it records every call and plays a controller whose TCP arrives at
each target after a few polls, and whose safety flags a test can set.
"""

import math
import sys
import threading
import time

import pytest

from grasping.real.arm import MotionLimits, MotionRefused, UR5eArm, tool_tilt, top_down_pose
from grasping.real.drivers import MissingDriverError
from grasping.real.faults import CellFault, FaultKind
from tests.real_rig import RecordingRTDE

LIMITS = MotionLimits(x_m=(0.25, 0.80), y_m=(-0.45, 0.35), z_m=(0.06, 0.45))


@pytest.fixture
def rig():
    fake = RecordingRTDE()
    return fake, UR5eArm(fake, fake, limits=LIMITS, poll_s=0.0)


@pytest.mark.parametrize(
    "pose, message",
    [
        (top_down_pose(0.90, 0.0, 0.2, 0.0), r"x=0.9000 m is outside the cell's limits \[0.25, 0.8\]"),
        (top_down_pose(0.5, -0.60, 0.2, 0.0), r"y=-0.6000 m is outside"),
        (top_down_pose(0.5, 0.0, 0.03, 0.0), r"z=0.0300 m is outside .*\[0.06, 0.45\]"),
        (top_down_pose(0.5, 0.0, 0.60, 0.0), r"z=0.6000 m is outside"),
        ([0.5, 0.0, 0.2, 0.0, 0.0, 0.0], r"tilt 180.0 deg"),  # tool pointing up
        ([0.5, 0.0, float("nan"), math.pi, 0, 0], "6 finite numbers"),
        ([0.5, 0.0, 0.2], "6 finite numbers"),
    ],
)
def test_target_outside_the_limits_is_refused_before_anything_is_sent(rig, pose, message):
    fake, arm = rig
    with pytest.raises(MotionRefused, match=message):
        arm.move_to(pose)
    with pytest.raises(MotionRefused, match=message):
        arm.move_joints_to(pose)
    assert fake.calls == []  # not even a state read: the check comes first


def test_speed_beyond_the_limit_is_refused(rig):
    fake, arm = rig
    with pytest.raises(MotionRefused, match=r"speed=2.5 m/s: must be in \(0, 1.0\]"):
        arm.move_to(top_down_pose(0.5, 0.0, 0.2, 0.0), speed=2.5)
    assert fake.calls == []


def test_a_valid_move_is_sent_once_and_arrives(rig):
    fake, arm = rig
    target = top_down_pose(0.6, -0.1, 0.15, 0.7)
    reached = arm.move_to(target, speed=0.3)
    assert fake.sent_motions() == [("moveL", (target, 0.3, arm.accel_m_s2, True))]
    assert reached == pytest.approx(target)
    # the safety state was read before the command went out
    names = [c[0] for c in fake.calls]
    assert names.index("isProtectiveStopped") < names.index("moveL")
    arm.move_joints_to(top_down_pose(0.5, 0.0, 0.3, 0.0))
    assert [c[0] for c in fake.sent_motions()] == ["moveL", "moveJ_IK"]


def test_top_down_pose_points_down_at_any_yaw():
    for yaw in (0.0, 0.5, -1.2, math.pi / 2, 3.0):
        assert tool_tilt(top_down_pose(0.5, 0.0, 0.2, yaw)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "setup, kind",
    [
        (lambda f: setattr(f, "protective", True), FaultKind.PROTECTIVE_STOP),
        (lambda f: setattr(f, "estop", True), FaultKind.EMERGENCY_STOP),
        (lambda f: setattr(f, "safety_mode", 9), FaultKind.SAFETY_FAULT),
        (lambda f: setattr(f, "connected", False), FaultKind.CONNECTION_LOST),
    ],
)
def test_a_faulted_controller_gets_no_motion(rig, setup, kind):
    fake, arm = rig
    setup(fake)
    with pytest.raises(CellFault) as info:
        arm.move_to(top_down_pose(0.5, 0.0, 0.2, 0.0))
    assert info.value.kind == kind and fake.sent_motions() == []


def test_protective_stop_during_a_motion_halts_it(rig):
    fake, arm = rig
    fake.polls_per_move = 50

    def collide():
        if fake.polls_left == 40:
            fake.protective = True

    fake.on_poll = collide
    with pytest.raises(CellFault) as info:
        arm.move_to(top_down_pose(0.5, 0.1, 0.1, 0.0))
    assert info.value.kind == FaultKind.PROTECTIVE_STOP and info.value.recoverable
    assert fake.calls[-1][0] == "stopL"


def test_lost_link_during_a_motion(rig):
    fake, arm = rig
    fake.polls_per_move = 50
    fake.on_poll = lambda: setattr(fake, "connected", fake.polls_left > 45)
    with pytest.raises(CellFault) as info:
        arm.move_to(top_down_pose(0.5, 0.1, 0.1, 0.0))
    assert info.value.kind == FaultKind.CONNECTION_LOST and not info.value.recoverable


def test_motion_that_ends_short_of_its_target_is_a_fault(rig):
    fake, arm = rig
    fake.arrive = False
    with pytest.raises(CellFault, match="ended 30.0 mm from its target") as info:
        arm.move_to(top_down_pose(0.5, 0.1, 0.1, 0.0))
    assert info.value.kind == FaultKind.MOTION_FAILED


def test_stop_from_another_thread_halts_a_motion():
    fake = RecordingRTDE(polls_per_move=10**9)
    arm = UR5eArm(fake, fake, limits=LIMITS, poll_s=0.001)
    threading.Timer(0.05, arm.stop).start()
    t0 = time.monotonic()
    with pytest.raises(CellFault) as info:
        arm.move_to(top_down_pose(0.5, 0.1, 0.1, 0.0))
    assert info.value.kind == FaultKind.STOPPED and time.monotonic() - t0 < 2.0
    assert fake.calls[-1][0] == "stopL"


def test_connect_without_the_driver_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # as on a machine without the real extra
    with pytest.raises(MissingDriverError, match=r"pip install 'grasping-student\[real\]'"):
        UR5eArm.connect("192.0.2.1", limits=LIMITS)


def test_limits_validation_names_the_field():
    with pytest.raises(ValueError, match=r"MotionLimits.z_m=\(0.4, 0.1\)"):
        MotionLimits(x_m=(0.0, 1.0), y_m=(0.0, 1.0), z_m=(0.4, 0.1))
    assert MotionLimits.from_dict(LIMITS.to_dict()) == LIMITS
