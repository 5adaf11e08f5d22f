"""What the project knows about a robot model: its arms, grippers, end-effector sites, home pose, cameras.

A :class:`RobotSpec` builds a fresh ``mujoco.MjSpec`` of the robot alone (base at the origin, names as
in the source model); scenes attach it under the prefix ``robot/``. Names in a spec are those of the
source model; :class:`dostwins.robots.binding.RobotBinding` resolves them in a compiled scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import mujoco

ROBOT_PREFIX = "robot/"
OPTION_FIELDS = ("timestep", "integrator", "cone", "impratio", "iterations", "ls_iterations", "noslip_iterations",
                 "tolerance", "solver", "jacobian", "gravity")


def align_for_attach(parent: mujoco.MjSpec, child: mujoco.MjSpec) -> None:
    """Give ``child`` the physics options and near plane of ``parent`` before ``parent.attach(child)``:
    the parent's values win either way; this only keeps the attach step from warning about it."""
    for f in OPTION_FIELDS:
        setattr(child.option, f, getattr(parent.option, f))
    child.visual.map.znear = parent.visual.map.znear


@dataclass(frozen=True)
class GripperSpec:
    """A parallel gripper driven by one actuator command (several actuators move together if listed)."""

    actuators: tuple[str, ...]
    open_ctrl: tuple[float, ...]  # per actuator: control value when fully open
    closed_ctrl: tuple[float, ...]  # per actuator: control value when fully closed
    finger_joints: tuple[str, ...]  # joints whose positions measure the opening
    finger_open: tuple[float, ...]  # their positions when fully open
    finger_closed: tuple[float, ...]  # and when fully closed (nothing between the fingers)
    # bodies whose collision geoms touch what is gripped (pads, fingertips); default: the finger joints' bodies
    finger_bodies: tuple[str, ...] = ()


@dataclass(frozen=True)
class ArmSpec:
    name: str  # "arm" for single-arm robots; "left" / "right" for bimanual ones
    joints: tuple[str, ...]
    actuators: tuple[str, ...]  # position actuators, one per joint, in the same order
    ee_site: str  # the tool centre point between the fingertips
    gripper: GripperSpec
    home: tuple[float, ...]  # joint positions of the home pose: the tool pointing down at the table


@dataclass(frozen=True)
class CameraMount:
    """A camera carried by the robot (a wrist camera): pose in the frame of ``body``."""

    name: str
    body: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    fovy: float = 60.0


@dataclass(frozen=True)
class RobotSpec:
    name: str
    description: str
    source: str  # where the model comes from (package and file)
    arms: tuple[ArmSpec, ...]
    build: Callable[[], mujoco.MjSpec]
    cameras: tuple[CameraMount, ...] = ()  # cameras the project adds to the model
    wrist_cameras: dict[str, str] = field(default_factory=dict)  # view name -> camera name in the robot model
    # where the base goes relative to the centre of a tabletop workspace (x: towards the robot)
    base_offset: tuple[float, float, float] = (-0.5, 0.0, 0.0)
    base_yaw: float = 0.0  # radians; the base's x axis points at the workspace
    notes: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def dof(self) -> int:
        return sum(len(a.joints) for a in self.arms)
