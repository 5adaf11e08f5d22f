"""Where the camera being calibrated sits, for hand-eye: fixed in the cell (eye-to-hand) or carried by the robot
(eye-in-hand), and the frame its calibrated pose is written in.

A fixed camera's pose is written in the scene's world frame (the robot base's pose in the scene: ``--scene``), or
in the robot's base frame when no scene is given. A carried camera (``--camera`` names one of the robot's cameras:
a view name such as ``wrist`` or the camera's name in the robot model) is written in the frame of the body it is
mounted on, as ``[robot.cameras.<name>]`` calibrations are (dostwins.scene.robot_cameras).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..robots.spec import ROBOT_PREFIX, RobotSpec
from .camera import Mount
from .handeye import EYE_IN_HAND, EYE_TO_HAND
from .transforms import invert, pose


def robot_camera_body(robot: RobotSpec, camera: str) -> str | None:
    """The robot model's body that carries ``camera`` (a view name or a camera name of the robot), or None when the
    robot carries no such camera."""
    name = camera[len(ROBOT_PREFIX):] if camera.startswith(ROBOT_PREFIX) else camera
    name = robot.wrist_cameras.get(name, name)
    for mount in robot.cameras:
        if mount.name == name:
            return mount.body
    c = robot.build().camera(name)
    return None if c is None else c.parent.name


def camera_mount(robot: RobotSpec, camera: str | None, T_world_base: np.ndarray | None = None,
                 scene_name: str | None = None, arm: int = 0) -> Mount:
    """The mount of ``camera`` on ``robot``'s cell (``T_world_base``: the robot base in the scene's world;
    ``arm``: the arm whose tool pose the robot states give)."""
    body = None if camera is None else robot_camera_body(robot, camera)
    if body is None:
        if T_world_base is None:
            return Mount(EYE_TO_HAND, np.eye(4), f"{robot.name}'s base frame (no scene given: with --scene the pose "
                                                 f"is in the scene's world frame)")
        return Mount(EYE_TO_HAND, T_world_base, f"the world frame of scene {scene_name}")
    return Mount(EYE_IN_HAND, mount_to_tcp(robot, body, arm), f"the frame of {ROBOT_PREFIX}{body}, the body carrying "
                                                              f"it")


def mount_to_tcp(robot: RobotSpec, body: str, arm: int = 0) -> np.ndarray:
    """T_body_tcp: the tool centre point of ``arm`` in the frame of ``body``; an error when the two move apart (a
    joint between them: the camera is on another arm, or not on the hand)."""
    model = robot.build().compile()
    data = mujoco.MjData(model)
    b = model.body(body).id
    s = model.site(robot.arms[arm].ee_site).id
    found = []
    for q in (model.qpos0, model.qpos0 + 0.1):  # two configurations: the transform must not change
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        T_b = pose(data.xmat[b].reshape(3, 3), data.xpos[b])
        T_s = pose(data.site_xmat[s].reshape(3, 3), data.site_xpos[s])
        found.append(invert(T_b) @ T_s)
    if np.abs(found[0] - found[1]).max() > 1e-6:
        raise ValueError(f"the camera's body {body!r} moves relative to the tool centre point of {robot.name}'s "
                         f"{robot.arms[arm].name} arm (the arm the robot states give): hand-eye needs the camera "
                         f"rigidly on that arm's hand")
    return found[0]

