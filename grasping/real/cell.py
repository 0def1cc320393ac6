"""``RealCell``: the UR5e + 2F-85 + D415 cell behind the same ``grasping.cell.Cell`` protocol as the sim.

Composition: ``UR5eArm`` (motion, limits, faults), ``Robotiq2F85`` (fingers, object detection),
``D415Camera`` (RGB-D), a ``Calibration`` (camera pose, depth scale) and a ``ResetSequence``. Everything
that can be checked without hardware is checked at construction: the calibration file (a corrupt one
raises ``CalibrationError`` naming file and field), that it was made at the camera's resolution, that
the home and drop poses, every reset step and the whole graspable workspace lie inside the motion
limits. Hardware is opened in ``__enter__`` and released in ``__exit__``.

A pick follows the paper: open fully, descend over the pixel to the 3x3 mean height of the last
heightmap (less ``grasp_depth_m``), close, lift; success is the gripper still reporting an object
after the lift (a block that slipped lets the fingers close fully). A held block is dropped into the
small box in the right-hand box, and the arm returns home, out of the camera's view.

The cell frame is the robot base frame: the workspace's pixel grid is placed there by
``workspace_x_min_m``/``workspace_y_min_m`` (row -> x, col -> y as everywhere).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

from grasping.geometry import AngleGrid, Workspace, gripper_yaw
from grasping.real.arm import MotionRefused, UR5eArm, top_down_pose
from grasping.real.calibration import Calibration, CalibrationError, load_calibration
from grasping.real.camera import D415Camera
from grasping.real.cell_config import RealCellConfig
from grasping.real.faults import CellFault
from grasping.real.gripper import Robotiq2F85
from grasping.real.heightmap import rgbd_to_heightmap
from grasping.types import Grasp, Observation, PickOutcome


class RealCell:
    """The real grasping cell. ``with RealCell(RealCellConfig.from_file(...)) as cell: cell.observe() ...``."""

    def __init__(
        self,
        config: RealCellConfig,
        *,
        arm: UR5eArm | None = None,
        gripper: Robotiq2F85 | None = None,
        camera: Any = None,
        calibration: Calibration | None = None,
    ) -> None:
        self.config = config
        self._workspace = config.workspace
        self.calibration = calibration if calibration is not None else load_calibration(config.calibration_path)
        intr = self.calibration.intrinsics
        if intr is not None and (intr.width, intr.height) != (config.camera.width, config.camera.height):
            raise CalibrationError(
                file=config.calibration_path,
                field="intrinsics",
                message=f"calibrated at {intr.width}x{intr.height}, but the camera is set to stream "
                f"{config.camera.width}x{config.camera.height}; recalibrate or change the camera mode",
            )
        self._check_reachable()
        self.arm, self.gripper, self.camera = arm, gripper, camera
        self._owned: list[str] = []
        self._last: Observation | None = None
        self.picks = 0
        self.successes = 0
        self.last_fault: str | None = None

    @classmethod
    def from_file(cls, path: str, *, scale: str | None = None) -> RealCell:
        """The cell of a config file (the form a cell service config names: ``grasping.real.cell:RealCell.from_file``);
        the calibration is loaded and checked here, before anything connects or moves."""
        return cls(RealCellConfig.from_file(path, scale=scale))

    def _check_reachable(self) -> None:
        cfg, lim, ws = self.config, self.config.limits, self._workspace
        for name in ("home_pose", "drop_pose"):
            try:
                lim.check(getattr(cfg, name))
            except MotionRefused as exc:
                raise MotionRefused(f"RealCellConfig.{name}: {exc}") from None
        cfg.reset.check(lim)
        m = ws.margin_m
        lo_z = cfg.table_z_m + cfg.min_tip_height_m
        hi_z = cfg.table_z_m + cfg.approach_m + 0.3  # a grasp on a 30 cm pile still has room to approach
        for x in (ws.x_min_m + m, ws.x_max_m - m):
            for y in (ws.y_min_m + m, ws.y_max_m - m):
                for z in (lo_z, min(hi_z, lim.z_m[1])):
                    try:
                        lim.check(top_down_pose(x, y, z, 0.0))
                    except MotionRefused as exc:
                        raise MotionRefused(f"the graspable workspace is not inside the motion limits: {exc}") from None

    # ------------------------------------------------------------------------------ Cell protocol

    @property
    def workspace(self) -> Workspace:
        return self._workspace

    def __enter__(self) -> RealCell:
        cfg = self.config
        try:
            if self.arm is None:
                if not cfg.robot_host:
                    raise ValueError(
                        "RealCellConfig.robot_host is empty: set the UR controller's address in the cell config"
                    )
                self.arm = UR5eArm.connect(cfg.robot_host, limits=cfg.limits, tcp_offset=cfg.tcp_offset)
                self._owned.append("arm")
            if self.gripper is None:
                self.gripper = Robotiq2F85(cfg.robot_host, cfg.gripper_port)
                self._owned.append("gripper")
            if not self.gripper.connected:
                self.gripper.connect()
            self.gripper.activate()
            if self.camera is None:
                self.camera = D415Camera(cfg.camera).start()
                self._owned.append("camera")
            self._check_live_intrinsics()
            self.home()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.arm is not None:
                self.arm.stop()
        finally:
            self._release()

    def _release(self) -> None:
        if "camera" in self._owned and self.camera is not None:
            self.camera.stop()
        if "gripper" in self._owned and self.gripper is not None:
            self.gripper.disconnect()
        if "arm" in self._owned and self.arm is not None:
            self.arm.disconnect()
        self._owned.clear()

    def _check_live_intrinsics(self) -> None:
        cal = self.calibration.intrinsics
        live = self.camera.intrinsics
        if (
            cal is not None
            and max(abs(cal.fx - live.fx), abs(cal.fy - live.fy), abs(cal.cx - live.cx), abs(cal.cy - live.cy)) > 2.0
        ):
            raise CalibrationError(
                file=self.config.calibration_path,
                field="intrinsics",
                message=f"the connected camera's intrinsics {live.to_dict()} differ from the calibrated "
                f"{cal.to_dict()} by more than 2 px: a different camera or mode; recalibrate",
            )

    def observe(self) -> Observation:
        frame = self.camera.capture()
        depth, rgb = rgbd_to_heightmap(
            frame.depth_m,
            frame.rgb,
            intrinsics=frame.intrinsics,
            cam_to_base=self.calibration.pose,
            workspace=self._workspace,
            depth_scale=self.calibration.depth_scale,
            table_z_m=self.config.table_z_m,
        )
        self._last = Observation(
            depth_m=depth,
            workspace=self._workspace,
            rgb=rgb,
            info={
                "cell": "real",
                "captured_utc": datetime.now(UTC).isoformat(),
                "camera_timestamp_ms": getattr(frame, "timestamp_ms", None),
            },
        )
        return self._last

    def grasp_pose(self, grasp: Grasp) -> tuple[float, float, float, float]:
        """(x, y, fingertip z, tool yaw) in the base frame for a grasp on the last observation."""
        ws = self._workspace
        AngleGrid(grasp.n_angles).check(grasp.angle_index)
        if not ws.in_graspable(grasp.row, grasp.col):
            raise ValueError(
                f"grasp at (row={grasp.row}, col={grasp.col}) is outside the graspable area "
                f"[{ws.margin_px}, {ws.size_px - ws.margin_px}) of the {ws.size_px} px workspace"
            )
        if self._last is None:
            self.observe()
        depth = self._last.depth_m
        r, c = grasp.row, grasp.col
        height = float(depth[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].mean())
        cfg = self.config
        z = cfg.table_z_m + max(height - cfg.grasp_depth_m, cfg.min_tip_height_m)
        x, y = ws.pixel_to_metre(r, c)
        closing = gripper_yaw(AngleGrid(grasp.n_angles).angle(grasp.angle_index))
        # the fingers are symmetric: of the two tool yaws that align them, take the one nearer zero (less wrist turn)
        yaw = math.remainder(closing + cfg.gripper_yaw_offset_rad, math.pi)
        return float(x), float(y), float(z), float(yaw)

    def pick(self, grasp: Grasp) -> PickOutcome:
        """The paper's pick; ``outcome.pose`` holds the closing axis' world yaw, ``info['tool_yaw']`` the wrist's."""
        cfg = self.config
        x, y, z, yaw = self.grasp_pose(grasp)
        above = top_down_pose(x, y, z + cfg.approach_m, yaw)
        at = top_down_pose(x, y, z, yaw)
        for p in (above, at):  # both checked before the first motion of the pick
            cfg.limits.check(p)
        try:
            self.gripper.open_fingers()
            self.arm.move_to(above)
            self.arm.move_to(at, speed=cfg.descend_speed_m_s)
            closed = self.gripper.close_fingers(speed=cfg.grasp_speed, force=cfg.grasp_force)
            self.arm.move_to(above, speed=cfg.descend_speed_m_s)
            after = self.gripper.object_status()
            success = closed.holding and after == closed.object_status
            if success:
                self.arm.move_joints_to(cfg.drop_pose)
                self.gripper.open_fingers()
            self.home()
        except CellFault as exc:
            self.last_fault = str(exc)
            raise
        self.picks += 1
        self.successes += int(success)
        self._last = None  # the scene changed: the next pick needs a new observation
        closing = math.remainder(yaw - cfg.gripper_yaw_offset_rad, math.pi)
        return PickOutcome(
            grasp=grasp,
            success=bool(success),
            pose=(x, y, z, closing),
            info={
                "tool_yaw": yaw,
                "closed_position": closed.position,
                "opening_m": closed.opening_m,
                "object_status": closed.object_status.name,
                "after_lift": after.name,
            },
        )

    def reset_scene(self) -> None:
        try:
            self.config.reset.run(self.arm, self.gripper)
            self.home()
        except CellFault as exc:
            self.last_fault = str(exc)
            raise
        self._last = None

    def home(self) -> None:
        self.arm.move_joints_to(self.config.home_pose)

    def stop(self) -> None:
        if self.arm is not None:
            self.arm.stop()

    def status(self) -> dict[str, Any]:
        return {
            "cell": "real",
            "connected": self.arm is not None and bool(self.arm.status().get("connected")),
            "arm": self.arm.status() if self.arm is not None else None,
            "gripper": self.gripper.status() if self.gripper is not None else None,
            "camera": self.camera.status() if self.camera is not None and hasattr(self.camera, "status") else None,
            "picks": self.picks,
            "successes": self.successes,
            "last_fault": self.last_fault,
            "calibration": self.config.calibration_path,
        }
