"""Hand-eye calibration: where a camera is relative to the robot, from board pictures and the arm's pose in each.

Two set-ups, one equation. Each picture i gives the board's pose in the camera ``B_i`` (PnP on the detected
corners) and the tool centre point's pose in the robot's base frame ``A_i`` (forward kinematics of the logged
joint positions, or the logged pose):

- eye-to-hand (a fixed camera, the board held by the gripper): ``B_i = X A_i Y`` with ``X`` the base in the camera
  (so the camera in the base frame is ``X^-1``) and ``Y`` the board in the TCP frame;
- eye-in-hand (a camera the robot carries, a fixed board): ``B_i = X A_i^-1 Y`` with ``X`` the TCP in the camera
  and ``Y`` the board in the base frame.

OpenCV's robot-world/hand-eye solver (``cv2.calibrateRobotWorldHandEye``, Shah's method) gives both unknowns in
closed form; they are then refined together by least squares on the corners' reprojection error in every
picture (intrinsics and distortion held), which weighs each picture by what it shows instead of by its PnP
rotation alone.

The robot states file (``--robot-states``) is a CSV with a header and one row per picture::

    image,joint1,joint2,joint3,joint4,joint5,joint6,joint7       (radians; the arm's joint names, any order)
    img_000.png,0.0,-0.785,0.0,-2.356,0.0,1.571,0.785

or, where the controller reports the tool pose instead (metres, wxyz, the TCP in the robot's base frame)::

    image,x,y,z,qw,qx,qy,qz

``image`` is a picture's file name as given on the command line (or just its base name).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..robots.spec import RobotSpec
from ..geometry import rotation_angle
from .transforms import from_pos_quat, from_rvec, invert, pose, to_rvec

POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
EYE_TO_HAND, EYE_IN_HAND = "eye-to-hand", "eye-in-hand"
MIN_ROTATION_DEG = 10.0  # the robot poses must turn the TCP at least this much between some two pictures


class StatesError(ValueError):
    """A robot states file that cannot be used; the message names the file (and row and column)."""


@dataclass(frozen=True)
class RobotStates:
    """The TCP pose in the base frame for each picture, by the name the file gives it."""

    path: Path
    poses: dict[str, np.ndarray]  # image name -> T_base_tcp (4x4)
    rows: dict[str, int]  # image name -> its row in the file (1 = the header)
    arm: int  # which arm of the robot the joint columns belong to (0 for poses)
    kind: str  # "joints" or "pose"

    def pose_of(self, image: Path) -> np.ndarray:
        """The TCP pose for a picture, matched by the name as given or by its base name."""
        for key in (str(image), image.name):
            if key in self.poses:
                return self.poses[key]
        raise StatesError(f"{self.path}: no row for image {image.name!r} (every picture needs the robot's state)")


def read_robot_states(path: Path, robot: RobotSpec | None) -> RobotStates:
    """Parse a robot states file (see the module docstring); joint positions go through the robot's forward
    kinematics (dostwins.robots.ik.RobotIK.forward, on the robot model alone: poses in its base frame)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such robot states file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise StatesError(f"{path}: cannot read: {e}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or not rows[0]:
        raise StatesError(f"{path}: empty (expected a header: image,<joint names> or image,{','.join(POSE_COLUMNS)})")
    header = [h.strip() for h in rows[0]]
    if header[0] != "image":
        raise StatesError(f"{path}: row 1: the first column must be 'image', got {header[0]!r}")
    cols = header[1:]
    if len(set(cols)) != len(cols):
        raise StatesError(f"{path}: row 1: a column is named twice ({', '.join(cols)})")
    if set(cols) == set(POSE_COLUMNS):
        kind, arm, order = "pose", 0, [cols.index(c) for c in POSE_COLUMNS]
    else:
        if robot is None:
            raise StatesError(f"{path}: joint columns need a robot to compute the TCP pose (give --robot or --scene)")
        kind = "joints"
        arm, order = _joint_columns(path, cols, robot)
    ik = None
    if kind == "joints":
        from ..robots.ik import RobotIK

        ik = RobotIK(robot)
        q_all = ik.arm_q(ik.q_home)
        offsets = np.cumsum([0] + [len(a.joints) for a in robot.arms])
    poses: dict[str, np.ndarray] = {}
    where: dict[str, int] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise StatesError(f"{path}: row {n}: {len(row)} values, the header has {len(header)}")
        name = row[0].strip()
        if not name:
            raise StatesError(f"{path}: row {n}: no image name")
        if name in poses:
            raise StatesError(f"{path}: row {n}: image {name!r} is already on row {where[name]}")
        values = []
        for col, cell in zip(cols, row[1:], strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise StatesError(f"{path}: row {n}, column {col!r}: not a number: {cell.strip()!r}") from None
            if not math.isfinite(v):
                raise StatesError(f"{path}: row {n}, column {col!r}: {cell.strip()!r} is not finite")
            values.append(v)
        v = np.array(values)[order]
        if kind == "pose":
            q = v[3:]
            norm = np.linalg.norm(q)
            if abs(norm - 1.0) > 1e-3:
                raise StatesError(f"{path}: row {n}: the quaternion (qw, qx, qy, qz) has norm {norm:.4f}, not 1")
            T = from_pos_quat(v[:3], q / norm)
        else:
            assert ik is not None
            q_all = q_all.copy()
            q_all[offsets[arm]: offsets[arm + 1]] = v
            p, quat = ik.forward(q_all)[arm]
            T = from_pos_quat(p, quat)
        poses[name], where[name] = T, n
    if not poses:
        raise StatesError(f"{path}: no rows after the header")
    return RobotStates(path, poses, where, arm, kind)


def _joint_columns(path: Path, cols: list[str], robot: RobotSpec) -> tuple[int, list[int]]:
    """The arm the joint columns name (all of its joints, nothing else) and their order in the file."""
    for i, arm in enumerate(robot.arms):
        if set(arm.joints) & set(cols):
            which = robot.name if len(robot.arms) == 1 else f"{robot.name}'s {arm.name} arm"
            unknown = [c for c in cols if c not in arm.joints]
            if unknown:
                raise StatesError(f"{path}: row 1: column {unknown[0]!r} is not a joint of {which} (joints: "
                                  f"{', '.join(arm.joints)})")
            missing = [j for j in arm.joints if j not in cols]
            if missing:
                raise StatesError(f"{path}: row 1: no column for joint {missing[0]!r} of {which} (joints: "
                                  f"{', '.join(arm.joints)})")
            return i, [cols.index(j) for j in arm.joints]
    joints = ", ".join(j for a in robot.arms for j in a.joints)
    raise StatesError(f"{path}: row 1: columns {', '.join(cols) or 'none'} are neither {robot.name}'s joints "
                      f"({joints}) nor the TCP pose ({', '.join(POSE_COLUMNS)})")


# ------------------------------------------------------------------------------------------------ solving
@dataclass(frozen=True)
class HandEye:
    mode: str  # EYE_TO_HAND or EYE_IN_HAND
    X: np.ndarray  # eye-to-hand: T_cam_base; eye-in-hand: T_cam_tcp (OpenCV camera axes)
    Y: np.ndarray  # eye-to-hand: T_tcp_board; eye-in-hand: T_base_board
    errors_px: list[float]  # per picture: RMS reprojection error (pixels) of the corners through X, A_i, Y
    pose_errors: list[tuple[float, float]]  # per picture: (mm, deg) between its PnP board pose and X A_i Y's
    rotation_span_deg: float  # the largest rotation of the TCP between two pictures

    @property
    def camera_pose(self) -> np.ndarray:
        """The camera (OpenCV axes) in the base frame (eye-to-hand) or in the TCP frame (eye-in-hand)."""
        return invert(self.X)


def solve_hand_eye(mode: str, T_base_tcp: list[np.ndarray], T_cam_board: list[np.ndarray],
                   object_points: list[np.ndarray], image_points: list[np.ndarray], K: np.ndarray,
                   dist: np.ndarray) -> HandEye:
    """Both unknowns of the set-up ``mode`` from n >= 3 pictures: closed form, then refined on reprojection error.
    ``object_points`` (board frame) and ``image_points`` (pixels) are each picture's detected corners."""
    if mode not in (EYE_TO_HAND, EYE_IN_HAND):
        raise ValueError(f"hand-eye mode {mode!r}: expected {EYE_TO_HAND} or {EYE_IN_HAND}")
    n = len(T_base_tcp)
    if n < 3 or len(T_cam_board) != n:
        raise ValueError(f"hand-eye needs at least 3 pictures with the board and the robot's state, got {n}")
    span = max(rotation_angle(T_base_tcp[i][:3, :3].T @ T_base_tcp[j][:3, :3]) for i in range(n) for j in range(i))
    span_deg = math.degrees(span)
    if span_deg < MIN_ROTATION_DEG:
        raise ValueError(f"the robot poses turn the tool by at most {span_deg:.1f} degrees between pictures: "
                         f"hand-eye needs rotations about different axes (turn the wrist by "
                         f">{MIN_ROTATION_DEG:g} degrees between pictures)")
    G = [T if mode == EYE_TO_HAND else invert(T) for T in T_base_tcp]
    # cv2: cTw = cTg gTb bTw, solving wTb and cTg: our B_i = cTw, G_i = gTb, X = cTg, Y = bTw
    R_b, t_b, R_x, t_x = cv2.calibrateRobotWorldHandEye(
        [B[:3, :3] for B in T_cam_board], [B[:3, 3].reshape(3, 1) for B in T_cam_board],
        [g[:3, :3] for g in G], [g[:3, 3].reshape(3, 1) for g in G], method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    X0, Y0 = pose(R_x, t_x), invert(pose(R_b, t_b))
    X, Y = _refine(X0, Y0, G, object_points, image_points, K, dist)
    errors, pose_errors = [], []
    for g, B, obj, img in zip(G, T_cam_board, object_points, image_points, strict=True):
        P = X @ g @ Y
        errors.append(float(np.sqrt(np.mean(np.sum((_project(P, obj, K, dist) - img) ** 2, axis=1)))))
        D = invert(B) @ P
        pose_errors.append((float(np.linalg.norm(D[:3, 3]) * 1000), math.degrees(rotation_angle(D[:3, :3]))))
    return HandEye(mode, X, Y, errors, pose_errors, span_deg)


def _project(T_cam_board: np.ndarray, obj: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    rvec, tvec = to_rvec(T_cam_board)
    return cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)[0].reshape(-1, 2)


def _refine(X: np.ndarray, Y: np.ndarray, G: list[np.ndarray], object_points: list[np.ndarray],
            image_points: list[np.ndarray], K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X and Y minimising every corner's reprojection error (robust to a few bad corners: soft L1, 1 px)."""
    from scipy.optimize import least_squares

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return from_rvec(p[0:3], p[3:6]), from_rvec(p[6:9], p[9:12])

    def residuals(p: np.ndarray) -> np.ndarray:
        x, y = unpack(p)
        return np.concatenate([(_project(x @ g @ y, obj, K, dist) - img).ravel()
                               for g, obj, img in zip(G, object_points, image_points, strict=True)])

    p0 = np.concatenate([*to_rvec(X), *to_rvec(Y)])
    fit = least_squares(residuals, p0, loss="soft_l1", f_scale=1.0, x_scale="jac", method="trf")
    return unpack(fit.x)
