"""Cameras the robot carries (wrist cameras): how a scene names them and calibrates them.

A scene calibrates one under ``[robot.cameras.<name>]``, the name a view of the robot (``wrist``: what
``TwinEnv`` observations call it) or the camera's name in the robot model (``cam`` of the WidowX, ``2f85/cam``
of the UR5e's Robotiq); in the compiled model the camera is ``robot/<camera name>``. The fields and their
precedence are those of a scene camera's calibration (dostwins.scene.cameras: inline fields, then the file's);
the pose is in the frame of the body the camera is mounted on, and a calibrated orientation fixes the camera
to that body (a model camera that tracked a target body stops tracking).
"""

from __future__ import annotations

from pathlib import Path

import mujoco

from dexvla.data.imagesize import ImageSize

from ..robots.spec import ROBOT_PREFIX, RobotSpec
from .cameras import (CALIBRATION_FIELDS, apply_camera_calibration, camera_pose, override_camera,
                      read_camera_calibration)
from .spec import RobotCameraSpec, SceneCamera, SceneError


def robot_camera_names(mj: mujoco.MjSpec) -> list[str]:
    """The cameras of the attached robot in ``mj``, by their names in the robot model."""
    return [c.name[len(ROBOT_PREFIX):] for c in mj.cameras if c.name.startswith(ROBOT_PREFIX)]


def calibrate_robot_cameras(mj: mujoco.MjSpec, robot: RobotSpec, cameras: dict[str, RobotCameraSpec],
                            size: ImageSize, source: str) -> dict[str, ImageSize]:
    """Apply the scene's robot camera calibrations to the attached robot's cameras in ``mj`` (before it is
    compiled). ``size`` is the render size of a robot camera that gives none. Returns {model camera name:
    size} of the calibrated cameras."""
    sizes: dict[str, ImageSize] = {}
    calibrated: dict[str, str] = {}
    for key, rc in cameras.items():
        at = f"{source}: robot.cameras.{key}"
        name = robot.wrist_cameras.get(key, key)
        c = mj.camera(ROBOT_PREFIX + name)
        if c is None:
            raise SceneError(f"{at}: {robot.name} carries no camera {key!r} (views: "
                             f"{', '.join(robot.wrist_cameras) or 'none'}; cameras: "
                             f"{', '.join(robot_camera_names(mj)) or 'none'})")
        if name in calibrated:
            raise SceneError(f"{at}: camera {name!r} is already calibrated as robot.cameras.{calibrated[name]}")
        calibrated[name] = key
        cam = SceneCamera(name=name, size=size.to_wh(), fovy=float(c.fovy), pos=[float(x) for x in c.pos],
                         body=c.parent.name)
        given = {f: getattr(rc, f) for f in CALIBRATION_FIELDS if getattr(rc, f) is not None}
        cam = override_camera(cam, given, at)
        if rc.calibration is not None:
            from_file = read_camera_calibration(Path(rc.calibration), ROBOT_PREFIX + name)
            cam = override_camera(cam, from_file, rc.calibration)
            given.update(from_file)
        _apply(c, cam, set(given))
        sizes[ROBOT_PREFIX + name] = cam.image_size
    return sizes


def _apply(c: mujoco.MjsCamera, cam: SceneCamera, given: set[str]) -> None:
    """Write what was calibrated into the camera; what was not keeps the robot model's value."""
    if "pos" in given:
        c.pos = cam.pos
    if given & {"quat", "lookat"}:
        c.quat = camera_pose(cam)[1]
        c.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        c.mode = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        c.targetbody = ""
    if given & {"intrinsics", "fovy"}:
        apply_camera_calibration(c, cam)
