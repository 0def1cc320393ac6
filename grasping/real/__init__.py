"""The real cell: UR5e (ur-rtde), Robotiq 2F-85 (URCap socket), RealSense D415, RGB-D -> heightmap, calibration.

Importing this package never imports a robot driver: ur-rtde and pyrealsense2 (the ``real`` extra,
``pip install 'grasping-student[real]'``) are imported inside the constructors that talk to hardware.
"""

from grasping.real.arm import MotionLimits, MotionRefused, UR5eArm, tool_tilt, top_down_pose
from grasping.real.calibration import Calibration, CalibrationError, load_calibration, save_calibration
from grasping.real.camera import CameraConfig, D415Camera, Frame
from grasping.real.cell import RealCell
from grasping.real.cell_config import RealCellConfig
from grasping.real.drivers import INSTALL_HINT, MissingDriverError
from grasping.real.faults import CellFault, FaultKind
from grasping.real.gripper import GripResult, ObjectStatus, Robotiq2F85
from grasping.real.hand_eye import (
    CalibrationFit,
    MarkerObservation,
    calibrate,
    calibration_grid,
    checkerboard_detector,
    collect_calibration,
    run_calibration,
)
from grasping.real.heightmap import Intrinsics, back_project, project, rgbd_to_heightmap
from grasping.real.reset import ResetSequence, ResetStep, TwoBoxLayout, two_box_reset

__all__ = [
    "INSTALL_HINT",
    "Calibration",
    "CalibrationError",
    "CalibrationFit",
    "CameraConfig",
    "CellFault",
    "D415Camera",
    "FaultKind",
    "Frame",
    "GripResult",
    "Intrinsics",
    "MarkerObservation",
    "MissingDriverError",
    "MotionLimits",
    "MotionRefused",
    "ObjectStatus",
    "RealCell",
    "RealCellConfig",
    "ResetSequence",
    "ResetStep",
    "Robotiq2F85",
    "TwoBoxLayout",
    "UR5eArm",
    "back_project",
    "calibrate",
    "calibration_grid",
    "checkerboard_detector",
    "collect_calibration",
    "load_calibration",
    "project",
    "rgbd_to_heightmap",
    "run_calibration",
    "save_calibration",
    "tool_tilt",
    "top_down_pose",
    "two_box_reset",
]
