"""Stand-ins for the hardware the real cell's tests cannot have: shared by tests/test_real_*.py.

- ``URCapServer``: a real TCP server on 127.0.0.1 speaking the Robotiq URCap's ASCII protocol, with a
  simulated finger position and object detection.
- ``RecordingRTDE``: the ur-rtde interface objects (control and receive in one), recording every call.
- ``render_boxes``: ray-cast depth and colour of boxes on a table through a pinhole camera.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np

from grasping.real.arm import top_down_pose
from grasping.real.heightmap import Intrinsics


class URCapServer:
    """A gripper on a socket: the test's stand-in for the URCap on the robot controller."""

    def __init__(self, *, newline=False, object_at=None, full_stroke_s=0.08):
        self.newline = newline
        self.object_at = object_at  # finger position where an object blocks the fingers (None: nothing)
        self.full_stroke_s = full_stroke_s
        self.regs = {
            "ACT": 0,
            "ATR": 0,
            "GTO": 0,
            "PRE": 0,
            "POS": 0,
            "SPE": 255,
            "FOR": 150,
            "STA": 0,
            "OBJ": 0,
            "FLT": 0,
        }
        self.activated_at = None
        self.target = 0
        self.pos = 0.0
        self.last = time.monotonic()
        self.log = []
        self.conns = []
        self.lock = threading.Lock()
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _advance(self):
        now = time.monotonic()
        dt, self.last = now - self.last, now
        if self.activated_at is not None and self.regs["STA"] == 1 and now - self.activated_at > 0.05:
            self.regs["STA"] = 3
        if self.regs["STA"] == 3 and self.regs["GTO"] == 1 and self.regs["OBJ"] == 0:
            rate = 255.0 / self.full_stroke_s * max(self.regs["SPE"], 1) / 255.0
            step = rate * dt
            closing = self.target > self.pos
            nxt = min(self.pos + step, self.target) if closing else max(self.pos - step, self.target)
            if closing and self.object_at is not None and self.pos <= self.object_at <= nxt:
                self.pos, self.regs["OBJ"] = float(self.object_at), 2
            else:
                self.pos = nxt
                if self.pos == self.target:
                    self.regs["OBJ"] = 3
        self.regs["POS"] = int(round(self.pos))

    def _handle(self, line):
        parts = line.split()
        with self.lock:
            self._advance()
            if parts[0] == "GET" and len(parts) == 2 and parts[1] in self.regs:
                return f"{parts[1]} {self.regs[parts[1]]}"
            if parts[0] == "SET" and len(parts) >= 3 and len(parts) % 2 == 1:
                for var, val in zip(parts[1::2], parts[2::2]):
                    v = int(val)
                    if var == "ACT":
                        self.regs["ACT"] = v
                        self.regs["STA"] = 1 if v else 0
                        self.activated_at = time.monotonic() if v else None
                    elif var == "POS":
                        self.target = v
                        self.regs["PRE"] = v
                        self.regs["OBJ"] = 0
                    elif var in self.regs:
                        self.regs[var] = v
                    else:
                        return "?"
                return "ack"
            return "?"

    def _serve(self):
        while True:
            try:
                conn, _ = self.srv.accept()
            except OSError:
                return
            self.conns.append(conn)
            with conn:
                buf = b""
                while True:
                    try:
                        data = conn.recv(1024)
                    except OSError:
                        break
                    if not data:
                        break
                    buf += data
                    while b"\n" in buf:
                        line, buf = buf.split(b"\n", 1)
                        text = line.decode().strip()
                        self.log.append(text)
                        reply = self._handle(text)
                        conn.sendall(reply.encode() + (b"\n" if self.newline else b""))

    def drop_clients(self):
        for c in self.conns:
            c.shutdown(socket.SHUT_RDWR)

    def close(self):
        self.srv.close()


MOTION_COMMANDS = {
    "moveL",
    "moveJ",
    "moveJ_IK",
    "moveL_FK",
    "speedL",
    "speedJ",
    "servoL",
    "servoJ",
    "movePath",
    "moveUntilContact",
    "forceMode",
    "jogStart",
}


class _Status:
    def __init__(self, op_id, running):
        self._id, self._running = op_id, running

    def operationId(self):
        return self._id

    def isAsyncOperationRunning(self):
        return self._running


class RecordingRTDE:
    """Both interfaces in one object: control (motions) and receive (state) share the simulated controller."""

    def __init__(self, *, polls_per_move=3):
        self.calls = []
        self.pose = top_down_pose(0.5, 0.0, 0.3, 0.0)
        self.target = None
        self.polls_left = 0
        self.polls_per_move = polls_per_move
        self.op_id = 0
        self.connected = True
        self.protective = False
        self.estop = False
        self.safety_mode = 1
        self.arrive = True  # False: the motion ends short of its target (blocked)
        self.on_poll = None

    def _rec(self, name, *args):
        self.calls.append((name, args))

    def _check_link(self):
        if not self.connected:
            raise RuntimeError("RTDE connection lost")

    # receive interface
    def isConnected(self):
        self._rec("isConnected")
        return self.connected

    def isProtectiveStopped(self):
        self._rec("isProtectiveStopped")
        return self.protective

    def isEmergencyStopped(self):
        self._rec("isEmergencyStopped")
        return self.estop

    def getSafetyMode(self):
        self._rec("getSafetyMode")
        return self.safety_mode

    def isProgramRunning(self):
        self._rec("isProgramRunning")
        return True

    def getActualTCPPose(self):
        self._rec("getActualTCPPose")
        self._check_link()
        return list(self.pose)

    # control interface
    def getAsyncOperationProgressEx(self):
        self._rec("getAsyncOperationProgressEx")
        self._check_link()
        if self.on_poll:
            self.on_poll()
        if self.polls_left > 0:
            self.polls_left -= 1
            if self.polls_left == 0 and self.target is not None:
                self.pose = (
                    list(self.target)
                    if self.arrive
                    else [self.target[0], self.target[1], self.target[2] + 0.03, *self.target[3:]]
                )
                self.target = None
            return _Status(self.op_id, True)
        return _Status(self.op_id, False)

    def _start(self, name, pose, *args):
        self._rec(name, list(pose), *args)
        self._check_link()
        self.op_id += 1
        self.target = list(pose)
        self.polls_left = self.polls_per_move
        return True

    def moveL(self, pose, speed, accel, asynchronous):
        return self._start("moveL", pose, speed, accel, asynchronous)

    def moveJ_IK(self, pose, speed, accel, asynchronous):
        return self._start("moveJ_IK", pose, speed, accel, asynchronous)

    def stopL(self, decel):
        self._rec("stopL", decel)
        self.target, self.polls_left = None, 0

    def stopJ(self, decel):
        self._rec("stopJ", decel)
        self.target, self.polls_left = None, 0

    def disconnect(self):
        self._rec("disconnect")

    def __getattr__(self, name):  # any other call is recorded too, so "nothing was sent" covers everything
        def record(*args):
            self._rec(name, *args)

        return record

    def sent_motions(self):
        return [c for c in self.calls if c[0] in MOTION_COMMANDS]


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def looking_down(position, *, yaw_deg=95.0, tilt_x_deg=8.0, tilt_y_deg=-5.0) -> np.ndarray:
    """A camera pose over the table: optical axis down, then turned and tilted by the given angles."""
    down = np.diag([1.0, -1.0, -1.0])
    t = np.eye(4)
    t[:3, :3] = (
        rot("z", math.radians(yaw_deg)) @ rot("x", math.radians(tilt_x_deg)) @ rot("y", math.radians(tilt_y_deg)) @ down
    )
    t[:3, 3] = position
    return t


def render_boxes(pose: np.ndarray, intr: Intrinsics, boxes, colours, *, table_z: float):
    """Ray-cast depth (along the optical axis) and colour of a table plane and boxes.

    A box is (centre x, centre y, half size along its own x, half size along its own y, yaw, bottom z,
    top z), heights relative to the table.
    """
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
    d = d_cam @ pose[:3, :3].T  # the ray parameter equals the camera-frame depth since d_cam.z = 1
    o = pose[:3, 3]
    depth = (table_z - o[2]) / d[..., 2]
    rgb = np.full(depth.shape + (3,), 90, dtype=np.uint8)
    for (bx, by, hx, hy, yaw, z0, z1), colour in zip(boxes, colours):
        rz = rot("z", -yaw)
        ob = rz @ (o - np.array([bx, by, table_z]))
        db = d @ rz.T
        lo = np.array([-hx, -hy, z0])
        hi = np.array([hx, hy, z1])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - ob) / db
            t2 = (hi - ob) / db
        t_near = np.minimum(t1, t2).max(axis=-1)
        t_far = np.maximum(t1, t2).min(axis=-1)
        hit = (t_near <= t_far) & (t_far > 0) & (t_near < depth)
        depth = np.where(hit, t_near, depth)
        rgb[hit] = colour
    return depth, rgb


def boxes_ground_truth(ws, boxes):
    """True height at every heightmap pixel centre, and a mask of pixels within 1 px of a box edge."""
    r, c = np.meshgrid(np.arange(ws.size_px), np.arange(ws.size_px), indexing="ij")
    x, y = ws.pixel_to_metre(r, c)
    gt = np.zeros(r.shape)
    near_edge = np.zeros(r.shape, dtype=bool)
    one_px = ws.res_m_per_px * math.sqrt(2)  # a pixel's centre-to-corner distance is under this
    for bx, by, hx, hy, yaw, _z0, z1 in boxes:
        lx = math.cos(yaw) * (x - bx) + math.sin(yaw) * (y - by)
        ly = -math.sin(yaw) * (x - bx) + math.cos(yaw) * (y - by)
        inside = (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
        gt = np.where(inside, np.maximum(gt, z1), gt)
        dx, dy = np.abs(lx) - hx, np.abs(ly) - hy
        dist = np.where(inside, np.minimum(-dx, -dy), np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)))
        near_edge |= dist <= one_px
    return gt, near_edge
