"""Camera intrinsics and calibration files.

A camera is a pinhole with either a vertical field of view (``fovy``, square pixels, centred principal
point) or full intrinsics ``[fx, fy, cx, cy]`` in pixels (x right, y down, origin at the top-left pixel
corner). A calibration file overrides what the scene says::

    # calibration/cameras/front.toml
    size = [640, 480]                # width, height (the order of every size in scene and calibration files)
    intrinsics = [615.2, 615.0, 321.4, 238.9]
    distortion = [-0.12, 0.08, 0.0004, -0.0002, -0.02]   # optional: OpenCV's k1, k2, p1, p2[, k3, ...]
    pos = [0.92, 0.01, 1.31]         # world frame (or the parent body's, for mounted cameras)
    quat = [0.61, 0.35, 0.36, 0.61]  # (w, x, y, z); or lookat = [...]

``dostwins calibrate camera`` writes these files from pictures of a calibration board. The twin renders a pinhole
camera: ``distortion`` is what recorded frames are undistorted with before they are compared with the twin's
(dostwins.calib.undistort); nothing in the twin's own rendering reads it.

Scene cameras name theirs in ``[[cameras]] calibration``; cameras the robot carries (the wrist camera) in
``[robot.cameras.<name>] calibration`` (dostwins.scene.robot_cameras), with the pose in the frame of the
body the camera is mounted on.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ..assets import read_toml
from ..geometry import look_at_quat
from .spec import SceneCamera, SceneError, check_camera

CALIBRATION_FIELDS = ("size", "intrinsics", "fovy", "distortion", "pos", "quat", "lookat", "up")


def read_camera_calibration(path: Path, camera: str) -> dict[str, Any]:
    """The fields of a camera calibration file (checked for unknown fields and a double orientation)."""
    data = read_toml(path, SceneError, f"camera calibration (camera {camera!r})")
    unknown = set(data) - set(CALIBRATION_FIELDS)
    if unknown:
        raise SceneError(f"{path}: unknown fields {sorted(unknown)} (fields: {', '.join(CALIBRATION_FIELDS)})")
    if "quat" in data and "lookat" in data:
        raise SceneError(f"{path}: give quat or lookat, not both")
    return data


def override_camera(cam: SceneCamera, data: dict[str, Any], where: str) -> SceneCamera:
    """``cam`` with the calibration fields in ``data`` (no calibration file left): what ``data`` says wins over
    the camera's way of aiming (quat or lookat) and of projecting (intrinsics or fovy)."""
    data = dict(data)
    if "quat" in data:
        data["lookat"] = None
    elif "lookat" in data:
        data["quat"] = None
    if "intrinsics" in data:
        data["fovy"] = None
    elif "fovy" in data:
        data["intrinsics"] = None
    out = replace(cam, **data, calibration=None)
    check_camera(out, where)
    return out


def camera_from_calibration(cam: SceneCamera, root: Path | None = None) -> SceneCamera:
    """``cam`` as its calibration file says (a relative path is taken under ``root``, default the working
    directory; scenes resolve theirs first: dostwins.scene.paths)."""
    path = Path(cam.calibration)
    path = path if path.is_absolute() or root is None else root / path
    return override_camera(cam, read_camera_calibration(path, cam.name), str(path))


def camera_pose(cam: SceneCamera) -> tuple[list[float], list[float]]:
    """(pos, quat) of a camera in its parent's frame, from pos and quat or lookat (default: at the origin,
    looking down the parent's -z)."""
    pos = list(cam.pos or [0.0, 0.0, 0.0])
    if cam.quat is not None:
        return pos, list(cam.quat)
    if cam.lookat is not None:
        return pos, list(look_at_quat(pos, cam.lookat, cam.up))
    return pos, [1.0, 0.0, 0.0, 0.0]


def apply_camera_calibration(c: mujoco.MjsCamera, cam: SceneCamera) -> None:
    """Set a MjsCamera's projection from ``cam`` (fovy, or fx/fy/cx/cy with the camera's resolution)."""
    w, h = cam.image_size.width, cam.image_size.height
    c.focal_pixel = [0.0, 0.0]  # MuJoCo's other ways of stating the projection: none on a new camera, but a
    c.principal_pixel = [0.0, 0.0]  # robot model's own camera may use them
    if cam.intrinsics is None:
        c.sensor_size = [0.0, 0.0]  # no sensor: fovy is what projects
        c.fovy = float(cam.fovy)
        return
    fx, fy, cx, cy = (float(v) for v in cam.intrinsics)
    c.resolution = [w, h]
    c.sensor_size = [float(w), float(h)]  # one length unit per pixel: focal lengths are then in pixels
    c.focal_length = [fx, fy]
    # MuJoCo's principal point is an offset of the frustum from the image centre, measured with the
    # opposite sign of the pixel offset in both axes (checked against renders in tests)
    c.principal_length = [w / 2.0 - cx, h / 2.0 - cy]


def intrinsics_matrix(model: mujoco.MjModel, camera: int, width: int, height: int) -> np.ndarray:
    """The 3x3 pinhole matrix K (pixels; x right, y down) of a compiled camera rendered at width x height."""
    sx, sy = model.cam_sensorsize[camera]
    if sx > 0 and sy > 0:  # intrinsic camera
        fx_len, fy_len = model.cam_intrinsic[camera, :2]
        px, py = model.cam_intrinsic[camera, 2:]
        fx, fy = fx_len * width / sx, fy_len * height / sy
        cx, cy = width / 2.0 - px * width / sx, height / 2.0 - py * height / sy
    else:
        fy = height / (2.0 * math.tan(math.radians(model.cam_fovy[camera]) / 2.0))
        fx, cx, cy = fy, width / 2.0, height / 2.0
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def opencv_rotation(data: mujoco.MjData, camera: int) -> np.ndarray:
    """The world -> camera rotation of ``camera`` in OpenCV axes (x right, y down, z forward). MuJoCo's
    camera frame has x right, y up and looks along -z; its centre is ``data.cam_xpos[camera]``."""
    return (data.cam_xmat[camera].reshape(3, 3) * np.array([1.0, -1.0, -1.0])).T


def project(model: mujoco.MjModel, data: mujoco.MjData, camera: int, width: int, height: int,
            points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (u right, v down) of world points seen by ``camera`` (pinhole, no distortion)."""
    p = (np.asarray(points, dtype=np.float64) - data.cam_xpos[camera]) @ opencv_rotation(data, camera).T
    K = intrinsics_matrix(model, camera, width, height)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]], axis=-1)
