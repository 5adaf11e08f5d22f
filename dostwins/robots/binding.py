"""A robot inside a compiled scene: index arrays for its joints, actuators, sites and grippers."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import mat_to_quat, quat_conj, quat_mul, quat_to_mat
from .spec import ROBOT_PREFIX, ArmSpec, RobotSpec


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: tuple[str, ...], prefix: str) -> np.ndarray:
    out = []
    for n in names:
        i = mujoco.mj_name2id(model, kind, prefix + n)
        if i < 0:
            raise KeyError(f"{prefix + n!r} ({kind.name}) is not in the model")
        out.append(i)
    return np.asarray(out, dtype=np.int64)


@dataclass
class ArmBinding:
    spec: ArmSpec
    qpos: np.ndarray  # qpos addresses of the arm joints
    dof: np.ndarray  # dof addresses of the arm joints
    actuators: np.ndarray  # actuator ids, one per joint
    site: int  # the tool centre point site
    grip_actuators: np.ndarray
    grip_open: np.ndarray  # per gripper actuator: ctrl when open
    grip_closed: np.ndarray
    finger_qpos: np.ndarray
    finger_open: np.ndarray
    finger_closed: np.ndarray

    @property
    def n(self) -> int:
        return len(self.qpos)


class RobotBinding:
    """The robot of a scene (attached under ``prefix`` with its base at ``base_pos``/``base_quat``)."""

    def __init__(self, model: mujoco.MjModel, robot: RobotSpec, base_pos: np.ndarray, base_quat: np.ndarray,
                 prefix: str = ROBOT_PREFIX):
        self.model = model
        self.robot = robot
        self.prefix = prefix
        self.base_pos = np.asarray(base_pos, dtype=np.float64)
        self.base_quat = np.asarray(base_quat, dtype=np.float64)
        self.base_rot = quat_to_mat(self.base_quat)
        J, A, S = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_SITE
        self.arms: list[ArmBinding] = []
        for arm in robot.arms:
            joints = _ids(model, J, arm.joints, prefix)
            fingers = _ids(model, J, arm.gripper.finger_joints, prefix)
            self.arms.append(ArmBinding(
                spec=arm, qpos=model.jnt_qposadr[joints].copy(), dof=model.jnt_dofadr[joints].copy(),
                actuators=_ids(model, A, arm.actuators, prefix), site=int(_ids(model, S, (arm.ee_site,), prefix)[0]),
                grip_actuators=_ids(model, A, arm.gripper.actuators, prefix),
                grip_open=np.asarray(arm.gripper.open_ctrl, dtype=np.float64),
                grip_closed=np.asarray(arm.gripper.closed_ctrl, dtype=np.float64),
                finger_qpos=model.jnt_qposadr[fingers].copy(),
                finger_open=np.asarray(arm.gripper.finger_open, dtype=np.float64),
                finger_closed=np.asarray(arm.gripper.finger_closed, dtype=np.float64)))
        self.arm_actuators = np.concatenate([a.actuators for a in self.arms])
        self.grip_actuators = np.concatenate([a.grip_actuators for a in self.arms])
        self.home = np.concatenate([np.asarray(a.spec.home, dtype=np.float64) for a in self.arms])

    # ---- state
    def joint_positions(self, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate([data.qpos[a.qpos] for a in self.arms])

    def gripper_opening(self, data: mujoco.MjData, arm: int) -> float:
        """0 = closed, 1 = fully open, from the finger joints."""
        a = self.arms[arm]
        q = data.qpos[a.finger_qpos]
        frac = (q - a.finger_closed) / (a.finger_open - a.finger_closed)
        return float(np.clip(frac.mean(), 0.0, 1.0))

    def world_to_base(self, pos: np.ndarray, quat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        p = self.base_rot.T @ (np.asarray(pos) - self.base_pos)
        q = quat_mul(quat_conj(self.base_quat), quat) if quat is not None else None
        return p, q

    def base_to_world(self, pos: np.ndarray, quat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        p = self.base_rot @ np.asarray(pos) + self.base_pos
        q = quat_mul(self.base_quat, quat) if quat is not None else None
        return p, q

    def ee_pose(self, data: mujoco.MjData, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """The tool centre point of ``arm`` in the robot's base frame: (xyz, wxyz)."""
        s = self.arms[arm].site
        pos, quat = self.world_to_base(data.site_xpos[s], mat_to_quat(data.site_xmat[s]))
        return pos, quat

    # ---- commands
    def gripper_ctrl(self, commands: np.ndarray) -> np.ndarray:
        """Actuator controls of all grippers for commands in [0 (closed), 1 (open)], one per arm."""
        out = []
        for a, g in zip(self.arms, np.clip(commands, 0.0, 1.0), strict=True):
            out.append(a.grip_closed + g * (a.grip_open - a.grip_closed))
        return np.concatenate(out)

    def set_home(self, data: mujoco.MjData, q: np.ndarray | None = None, gripper: float = 1.0) -> None:
        """Put the arms at ``q`` (default: home) with the grippers at ``gripper`` and matching controls."""
        q = self.home if q is None else np.asarray(q, dtype=np.float64)
        i = 0
        for a in self.arms:
            data.qpos[a.qpos] = q[i: i + a.n]
            data.qpos[a.finger_qpos] = a.finger_closed + gripper * (a.finger_open - a.finger_closed)
            i += a.n
        data.ctrl[self.arm_actuators] = q
        data.ctrl[self.grip_actuators] = self.gripper_ctrl(np.full(len(self.arms), gripper))
