"""Recorded frames made pinhole: the twin renders every camera without lens distortion, so a real camera's frames
are undistorted with its calibration's ``distortion`` (OpenCV's model) before they are compared with the twin's.

The undistorted frame keeps the camera's size and intrinsics: pixel (u, v) of it shows what the twin's pinhole
camera with the calibrated ``intrinsics`` shows at (u, v). Where the lens saw nothing of the pinhole view (the
corners of a strongly barrel-distorted image) the frame is black.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dexvla.data.imagesize import ImageSize

from ..robots.spec import ROBOT_PREFIX
from ..scene.cameras import CALIBRATION_FIELDS, intrinsics_matrix, read_camera_calibration
from ..scene.spec import SceneCamera


class Undistorter:
    """Undistorts frames of one camera (the remap tables are computed once)."""

    def __init__(self, size: ImageSize, K: np.ndarray, distortion: list[float]):
        """``K``: the 3x3 intrinsics in dostwins' convention (principal point from the first pixel's corner)."""
        self.size = size
        self.K = np.asarray(K, dtype=np.float64).copy()
        self.distortion = np.asarray(distortion, dtype=np.float64)
        K_cv = self.K.copy()
        K_cv[:2, 2] -= 0.5  # OpenCV counts from the first pixel's centre
        self._maps = cv2.initUndistortRectifyMap(K_cv, self.distortion, None, K_cv, (size.width, size.height),
                                                 cv2.CV_32FC1)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The frame undistorted: same shape and dtype ((H, W) or (H, W, C))."""
        h, w = image.shape[:2]
        if (h, w) != (self.size.height, self.size.width):
            raise ValueError(f"a {w}x{h} frame, but the camera is calibrated at {self.size.width}x{self.size.height}")
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def calibration_undistorter(calibration: SceneCamera | Mapping[str, Any] | str | Path) -> Undistorter | None:
    """The undistorter of a camera calibration: a calibration file's path, its fields (``read_camera_calibration``)
    or a scene camera as calibrated; None when it has no distortion (or all zeros)."""
    if isinstance(calibration, (str, Path)):
        fields: Mapping[str, Any] = read_camera_calibration(Path(calibration), str(calibration))
    elif isinstance(calibration, SceneCamera):
        fields = {f: getattr(calibration, f) for f in CALIBRATION_FIELDS}
    else:
        fields = calibration
    dist = fields.get("distortion")
    if not dist or not any(dist):
        return None
    if fields.get("size") is None:
        raise ValueError("a calibration with distortion must give its size")
    size = ImageSize.from_wh(fields["size"])
    if fields.get("intrinsics") is not None:
        fx, fy, cx, cy = fields["intrinsics"]
    else:
        fy = size.height / (2 * math.tan(math.radians(fields.get("fovy") or 50.0) / 2))
        fx, cx, cy = fy, size.width / 2, size.height / 2
    return Undistorter(size, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), list(dist))


def undistort(image: np.ndarray, calibration: SceneCamera | Mapping[str, Any] | str | Path) -> np.ndarray:
    """``image`` undistorted with ``calibration`` (see :func:`calibration_undistorter`); unchanged without
    distortion. Replays and comparisons of many frames should keep an :class:`Undistorter` instead."""
    u = calibration_undistorter(calibration)
    return image if u is None else u(image)


def scene_undistorters(scene: Any) -> dict[str, Undistorter]:
    """{model camera name: Undistorter} of every camera of a built Scene whose calibration has a distortion: the
    scene's cameras and the cameras its robot carries. The intrinsics are the compiled camera's, at the size it
    renders."""
    wanted: dict[str, list[float]] = {}
    for cam in scene.spec.cameras:
        if cam.distortion:
            wanted[cam.name] = cam.distortion
    if scene.robot.name == scene.spec.robot.name:  # the scene's robot: its camera calibrations apply
        for key, rc in scene.spec.robot.cameras.items():
            dist = rc.distortion
            if rc.calibration is not None:
                dist = read_camera_calibration(Path(rc.calibration), key).get("distortion", dist)
            if dist:  # a view name (wrist) or the camera's name in the robot model
                name = ROBOT_PREFIX + scene.robot.wrist_cameras.get(key, key)
                wanted[name] = dist
    out = {}
    for name, dist in wanted.items():
        if not any(dist):
            continue
        size = scene.cameras[name]
        K = intrinsics_matrix(scene.model, scene.model.camera(name).id, size.width, size.height)
        out[name] = Undistorter(size, K, dist)
    return out
