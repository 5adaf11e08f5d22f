"""Controller calibration: per-joint PD gains, damping, armature, friction loss, and an actuation delay.

A calibration file (TOML, under ``calibration/<robot>/``) overrides what the robot model says::

    robot = "panda"
    delay_s = 0.004                      # commands reach the joints this long after they are issued
    [joints.joint1]                      # names as in the robot model; any subset of joints and fields
    kp = 4500.0                          # position gain of the joint's position actuator (N m / rad)
    kv = 450.0                           # its velocity (damping) gain
    damping = 0.0                        # passive joint damping
    armature = 0.1                       # reflected rotor inertia
    frictionloss = 0.0                   # dry friction

``dostwins.calib`` (system identification) writes these files; scenes name one in ``[robot] calibration``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco

from ..assets import read_toml
from .spec import ROBOT_PREFIX, RobotSpec

JOINT_FIELDS = ("kp", "kv", "damping", "armature", "frictionloss")


class CalibrationError(ValueError):
    pass


@dataclass
class Calibration:
    robot: str
    delay_s: float = 0.0
    joints: dict[str, dict[str, float]] = field(default_factory=dict)
    source: str = "defaults"

    @classmethod
    def load(cls, path: str | Path, robot: RobotSpec | None = None) -> Calibration:
        path = Path(path)
        data = read_toml(path, CalibrationError, "calibration file")
        name = data.get("robot")
        if not isinstance(name, str):
            raise CalibrationError(f"{path}: needs robot = \"<name>\"")
        if robot is not None and name != robot.name:
            raise CalibrationError(f"{path}: calibrates {name!r}, the scene's robot is {robot.name!r}")
        delay = data.get("delay_s", 0.0)
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not 0 <= delay < 1:
            raise CalibrationError(f"{path}: delay_s must be a number of seconds in [0, 1), got {delay!r}")
        joints = data.get("joints", {})
        if not isinstance(joints, dict):
            raise CalibrationError(f"{path}: [joints] must be a table")
        known = {j for arm in robot.arms for j in arm.joints} if robot is not None else None
        for jname, vals in joints.items():
            if known is not None and jname not in known:
                raise CalibrationError(f"{path}: joints.{jname}: not an arm joint of {robot.name}")
            if not isinstance(vals, dict):
                raise CalibrationError(f"{path}: joints.{jname} must be a table")
            for k, v in vals.items():
                if k not in JOINT_FIELDS:
                    raise CalibrationError(f"{path}: joints.{jname}.{k}: unknown (fields: {', '.join(JOINT_FIELDS)})")
                if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                    raise CalibrationError(f"{path}: joints.{jname}.{k} must be a number >= 0, got {v!r}")
        return cls(robot=name, delay_s=float(delay), joints={j: dict(v) for j, v in joints.items()}, source=str(path))

    def apply(self, model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> None:
        """Write the parameters into a compiled model (in place)."""
        act_of = {j: a for arm in robot.arms for j, a in zip(arm.joints, arm.actuators, strict=True)}
        for jname, vals in self.joints.items():
            jid = model.joint(prefix + jname).id
            dof = model.jnt_dofadr[jid]
            aid = model.actuator(prefix + act_of[jname]).id
            if "kp" in vals:
                model.actuator_gainprm[aid, 0] = vals["kp"]
                model.actuator_biasprm[aid, 1] = -vals["kp"]
            if "kv" in vals:
                model.actuator_biasprm[aid, 2] = -vals["kv"]
            if "damping" in vals:
                model.dof_damping[dof] = vals["damping"]
            if "armature" in vals:
                model.dof_armature[dof] = vals["armature"]
            if "frictionloss" in vals:
                model.dof_frictionloss[dof] = vals["frictionloss"]

    @classmethod
    def read(cls, model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> Calibration:
        """The parameters a compiled model holds now (what a calibration file would override)."""
        joints = {}
        for arm in robot.arms:
            for jname, aname in zip(arm.joints, arm.actuators, strict=True):
                dof = model.jnt_dofadr[model.joint(prefix + jname).id]
                aid = model.actuator(prefix + aname).id
                joints[jname] = {"kp": float(model.actuator_gainprm[aid, 0]),
                                 "kv": float(-model.actuator_biasprm[aid, 2]),
                                 "damping": float(model.dof_damping[dof]), "armature": float(model.dof_armature[dof]),
                                 "frictionloss": float(model.dof_frictionloss[dof])}
        return cls(robot=robot.name, joints=joints, source="model")

    def to_toml(self) -> str:
        lines = [f'robot = "{self.robot}"', f"delay_s = {self.delay_s!r}", ""]
        for jname, vals in self.joints.items():
            lines.append(f'[joints."{jname}"]')
            lines += [f"{k} = {float(v)!r}" for k, v in vals.items()]
            lines.append("")
        return "\n".join(lines)
