"""Recorded frames as the twin sees them: a real camera's lens distortion removed before comparison.

The twin renders pinhole images. A camera whose calibration carries ``distortion`` (OpenCV's model; a scene
camera's calibration file or inline field, or ``[robot.cameras.<name>]``'s) gets its recorded frames undistorted
to the compiled camera's intrinsics (:func:`dostwins.calib.undistort.scene_undistorters`) before PSNR and SSIM;
other cameras are compared as recorded.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from ..env import TwinEnv

Frame = Callable[[np.ndarray], np.ndarray]


def _same(img: np.ndarray) -> np.ndarray:
    return img


def undistorters(env: TwinEnv, views: list[str]) -> dict[str, Frame]:
    """Per view, the function a recorded frame goes through before it is compared with the twin's."""
    from ..calib.undistort import scene_undistorters

    found = scene_undistorters(env.scene)
    return {v: found.get(env.scene.camera_name(v), _same) for v in views}


def undistorter(env: TwinEnv, view: str) -> Frame:
    """The function a recorded frame of ``view`` goes through before it is compared with the twin's."""
    return undistorters(env, [view])[view]
