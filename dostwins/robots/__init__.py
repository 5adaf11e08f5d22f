"""Robot models (registry), their bindings in a compiled scene, and controllers."""

from .registry import get_robot, register_robot, robot_names
from .spec import ROBOT_PREFIX, ArmSpec, CameraMount, GripperSpec, RobotSpec

__all__ = ["ROBOT_PREFIX", "ArmSpec", "CameraMount", "GripperSpec", "RobotSpec", "get_robot", "register_robot",
           "robot_names"]
