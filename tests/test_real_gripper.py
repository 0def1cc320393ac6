"""The 2F-85 client against a real TCP server on 127.0.0.1 speaking the URCap's ASCII protocol.

The server simulates the gripper: activation takes a moment, fingers travel at a speed set by SPE, an
object placed at a finger position stops a closing grasp there (OBJ 2), and replies carry no newline
(as the URCap's do) unless a test asks for one.
"""

import time

import pytest

from grasping.real.faults import CellFault, FaultKind
from grasping.real.gripper import ObjectStatus, Robotiq2F85
from tests.real_rig import URCapServer


@pytest.fixture
def server():
    servers = []

    def make(**kw):
        s = URCapServer(**kw)
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.close()


@pytest.mark.parametrize("newline", [False, True])
def test_activate_open_close_and_detect_an_object(server, newline):
    srv = server(newline=newline, object_at=140)
    with Robotiq2F85("127.0.0.1", srv.port) as g:
        assert not g.is_active()
        g.activate()
        assert g.is_active()
        opened = g.open_fingers()
        assert opened.position == 0 and opened.object_status == ObjectStatus.AT_POSITION and not opened.holding
        assert opened.opening_m == pytest.approx(0.085)
        grasp = g.close_fingers(speed=200, force=100)
        assert grasp.object_status == ObjectStatus.DETECTED_CLOSING and grasp.holding
        assert grasp.position == 140 and 0.0 < grasp.opening_m < 0.085
        assert "SET POS 255 SPE 200 FOR 100 GTO 1" in srv.log
        # the object is taken away: closing again ends at the closed position, nothing held
        srv.object_at = None
        empty = g.close_fingers()
        assert empty.position == 255 and empty.object_status == ObjectStatus.AT_POSITION and not empty.holding
        st = g.status()
        assert st["connected"] and st["active"] and st["position"] == 255 and st["object"] == "AT_POSITION"
    assert not g.connected and g.status() == {"connected": False}


def test_bad_requests_are_refused_before_anything_is_sent(server):
    srv = server()
    with Robotiq2F85("127.0.0.1", srv.port) as g:
        with pytest.raises(CellFault, match="not activated") as info:
            g.close_fingers()
        assert info.value.kind == FaultKind.GRIPPER
        g.activate()
        n = len(srv.log)
        with pytest.raises(ValueError, match=r"position=300: must be an integer in \[0, 255\]"):
            g.move(300)
        assert len(srv.log) == n
        with pytest.raises(CellFault, match="refused 'SET XYZ 1'"):
            g.set(XYZ=1)


def test_a_gripper_that_never_arrives_times_out(server):
    srv = server(full_stroke_s=60.0)  # fingers barely move
    with Robotiq2F85("127.0.0.1", srv.port) as g:
        g.activate()
        t0 = time.monotonic()
        with pytest.raises(CellFault, match="timed out") as info:
            g.move(255, timeout_s=0.2)
        assert info.value.kind == FaultKind.GRIPPER and time.monotonic() - t0 < 2.0


def test_lost_connection_is_a_cell_fault(server):
    srv = server()
    g = Robotiq2F85("127.0.0.1", srv.port, timeout_s=0.5).connect()
    g.activate()
    srv.close()
    srv.drop_clients()  # the controller goes away mid-session
    with pytest.raises(CellFault, match="failed during 'GET POS'") as info:
        g.position()
    assert info.value.kind == FaultKind.CONNECTION_LOST and not g.connected
    with pytest.raises(CellFault, match="cannot reach") as info:
        Robotiq2F85("127.0.0.1", srv.port, timeout_s=0.5).connect()
    assert info.value.kind == FaultKind.CONNECTION_LOST
