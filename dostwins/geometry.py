"""Rotations and poses, in MuJoCo's conventions: quaternions are (w, x, y, z); Euler angles are extrinsic
x-y-z (roll about world x, then pitch about world y, then yaw about world z), i.e. R = Rz(yaw) Ry(pitch) Rx(roll)."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, dtype=np.float64).reshape(9))
    return q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.array([q[0], -q[1], -q[2], -q[3]])


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=np.float64), float(angle))
    return q


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion."""
    v = np.empty(3)
    q = np.asarray(q, dtype=np.float64)
    mujoco.mju_quat2Vel(v, q if q[0] >= 0 else -q, 1.0)
    return v


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return axis_angle_quat(v / angle, angle)


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    r, p, y = (float(a) for a in rpy)
    qx = axis_angle_quat([1, 0, 0], r)
    qy = axis_angle_quat([0, 1, 0], p)
    qz = axis_angle_quat([0, 0, 1], y)
    return quat_mul(qz, quat_mul(qy, qx))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    m = quat_to_mat(q)
    pitch = math.asin(max(-1.0, min(1.0, -m[2, 0])))
    if abs(m[2, 0]) < 1 - 1e-9:
        roll = math.atan2(m[2, 1], m[2, 2])
        yaw = math.atan2(m[1, 0], m[0, 0])
    else:  # gimbal lock: put it all in yaw
        roll = 0.0
        yaw = math.atan2(-m[0, 1], m[1, 1])
    return np.array([roll, pitch, yaw])


def look_at_quat(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0, 0, 1)) -> np.ndarray:
    """The orientation of a MuJoCo camera at ``eye`` looking at ``target`` (cameras look along their -z,
    with +y up in the image)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up: pick any right
        right = np.cross(fwd, [1.0, 0.0, 0.0] if abs(fwd[0]) < 0.9 else [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    return mat_to_quat(np.stack([right, cam_up, -fwd], axis=1))


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians) of rotation matrix ``R``."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def quat_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (radians) of the rotation between two orientations."""
    d = abs(float(np.dot(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))))
    return 2.0 * math.acos(min(1.0, d))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi
