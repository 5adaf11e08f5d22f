"""Rigid transforms as 4x4 matrices (``T_a_b`` maps points of frame b into frame a), and the one axis change
between OpenCV's camera frame (x right, y down, looking along +z) and MuJoCo's (x right, y up, looking along -z)."""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import mat_to_quat, quat_to_mat

CV_TO_MJ = np.diag([1.0, -1.0, -1.0])  # a camera's MuJoCo axes in its OpenCV axes (and back: its own inverse)


def pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def from_pos_quat(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """The transform of a MuJoCo pose (position, wxyz quaternion)."""
    return pose(quat_to_mat(np.asarray(quat, dtype=np.float64)), pos)


def to_pos_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, wxyz quaternion with w >= 0)."""
    q = mat_to_quat(T[:3, :3])
    return T[:3, 3].copy(), q if q[0] >= 0 else -q


def from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV's (rotation vector, translation) as a transform."""
    return pose(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0], tvec)


def to_rvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0].reshape(3), T[:3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return pose(R.T, -R.T @ t)


def camera_frame_mujoco(T_parent_cvcam: np.ndarray) -> np.ndarray:
    """A camera's pose in its parent frame with MuJoCo's camera axes, from the pose with OpenCV's."""
    T = T_parent_cvcam.copy()
    T[:3, :3] = T[:3, :3] @ CV_TO_MJ
    return T
