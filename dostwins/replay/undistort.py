"""Recorded frames as the twin sees them: a real camera's lens distortion removed before comparison.

The twin renders pinhole images. A camera whose calibration carries ``distortion`` (OpenCV's k1, k2, p1, p2[, k3,
...]; a scene camera's calibration file or inline field, or ``[robot.cameras.<name>]``'s) gets its recorded
frames undistorted to the twin camera's intrinsics (:func:`dostwins.calib.undistort.undistort`) before PSNR and
SSIM; other cameras are compared as recorded.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

from ..scene.cameras import intrinsics_matrix, read_camera_calibration

if TYPE_CHECKING:
    from ..env import TwinEnv

Frame = Callable[[np.ndarray], np.ndarray]


def _same(img: np.ndarray) -> np.ndarray:
    return img


def camera_distortion(env: TwinEnv, view: str) -> list[float] | None:
    """The distortion coefficients the scene calibrates ``view`` with (None: a pinhole camera)."""
    spec = env.scene.spec
    cam = env.scene.camera_name(view)
    for c in spec.cameras:
        if c.name == cam:
            return getattr(c, "distortion", None)  # scene cameras are merged with their calibration files
    for key, rc in spec.robot.cameras.items():
        name = env.robot.wrist_cameras.get(key, key)
        if cam == f"robot/{name}":
            if rc.calibration is not None:
                data = read_camera_calibration(rc.calibration, cam)
                if data.get("distortion") is not None:
                    return list(data["distortion"])
            return getattr(rc, "distortion", None)
    return None


def undistorter(env: TwinEnv, view: str) -> Frame:
    """The function a recorded frame of ``view`` goes through before it is compared with the twin's."""
    dist = camera_distortion(env, view)
    if not dist or not any(dist):
        return _same
    from ..calib.undistort import undistort  # OpenCV: only where a camera is distorted

    cam, size = env.views[view]
    K = intrinsics_matrix(env.model, env.model.camera(cam).id, size.width, size.height)
    coeffs = np.asarray(dist, dtype=np.float64)

    def frame(img: np.ndarray) -> np.ndarray:
        return undistort(img, K, coeffs)

    return frame
