"""Controller calibration: per-joint PD gains, damping, armature, friction loss, the gripper's drive and finger
friction, and an actuation delay.

A calibration file (TOML, under ``calibration/<robot>/``) overrides what the robot model says::

    robot = "panda"
    delay_s = 0.004                      # commands reach the joints this long after they are issued
    [joints.joint1]                      # names as in the robot model; any subset of joints and fields
    kp = 4500.0                          # position gain of the joint's position actuator (N m / rad)
    kv = 450.0                           # its velocity (damping) gain
    damping = 0.0                        # passive joint damping
    armature = 0.1                       # reflected rotor inertia
    frictionloss = 0.0                   # dry friction
    [gripper]                            # every gripper of the robot; any subset of the fields
    kp = 2000.0                          # position gain of the gripper actuator (per unit of its joint/tendon)
    kv = 44.7                            # its damping gain
    forcerange = [-100.0, 100.0]         # the actuator's force limits
    finger_friction = [1.0, 0.005, 0.0001]   # slide, torsion, roll of the finger pads' geoms

(dostwins.robots.gripper_drive says how the gripper fields map onto each robot's actuator.)
``dostwins.calib`` (system identification) writes these files; scenes name one in ``[robot] calibration``;
``Calibration.read(model, robot).to_toml()`` writes a compiled model's own values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import mujoco

from ..assets import read_toml
from .gripper_drive import GRIPPER_FIELDS, apply_gripper, read_gripper
from .spec import ROBOT_PREFIX, RobotSpec

JOINT_FIELDS = ("kp", "kv", "damping", "armature", "frictionloss")
TOP_FIELDS = ("robot", "delay_s", "joints", "gripper")


class CalibrationError(ValueError):
    pass


@dataclass
class Calibration:
    robot: str
    delay_s: float = 0.0
    joints: dict[str, dict[str, float]] = field(default_factory=dict)
    gripper: dict[str, float | list[float]] = field(default_factory=dict)
    source: str = "defaults"

    @classmethod
    def load(cls, path: str | Path, robot: RobotSpec | None = None) -> Calibration:
        path = Path(path)
        data = read_toml(path, CalibrationError, "calibration file")
        for key in data:
            if key not in TOP_FIELDS:
                raise CalibrationError(f"{path}: {key}: unknown field (fields: {', '.join(TOP_FIELDS)})")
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
        gripper = _check_gripper(data.get("gripper", {}), path)
        return cls(robot=name, delay_s=float(delay), joints={j: dict(v) for j, v in joints.items()},
                   gripper=gripper, source=str(path))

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
        if self.gripper:
            try:
                apply_gripper(model, robot, self.gripper, prefix)
            except ValueError as e:
                raise CalibrationError(f"{self.source}: gripper: {e}") from None

    @classmethod
    def read(cls, model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> Calibration:
        """The parameters a compiled model holds now (what a calibration file would override)."""
        joints = {}
        for arm in robot.arms:
            for jname, aname in zip(arm.joints, arm.actuators, strict=True):
                dof = model.jnt_dofadr[model.joint(prefix + jname).id]
                aid = model.actuator(prefix + aname).id
                joints[jname] = {"kp": float(model.actuator_gainprm[aid, 0]),
                                 "kv": float(-model.actuator_biasprm[aid, 2]) + 0.0,
                                 "damping": float(model.dof_damping[dof]), "armature": float(model.dof_armature[dof]),
                                 "frictionloss": float(model.dof_frictionloss[dof])}
        return cls(robot=robot.name, joints=joints, gripper=read_gripper(model, robot, prefix), source="model")

    def to_toml(self) -> str:
        lines = [f'robot = "{self.robot}"', f"delay_s = {self.delay_s!r}", ""]
        for jname, vals in self.joints.items():
            lines.append(f'[joints."{jname}"]')
            lines += [f"{k} = {float(v)!r}" for k, v in vals.items()]
            lines.append("")
        if self.gripper:
            lines.append("[gripper]")
            lines += [f"{k} = {_toml_number(v)}" for k, v in self.gripper.items()]
            lines.append("")
        return "\n".join(lines)


def _toml_number(v: float | list[float]) -> str:
    return f"[{', '.join(repr(float(x)) for x in v)}]" if isinstance(v, (list, tuple)) else repr(float(v))


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_gripper(vals: object, path: Path) -> dict[str, float | list[float]]:
    """The ``[gripper]`` table of a calibration file, checked (one-line errors naming the file and field)."""
    if not isinstance(vals, dict):
        raise CalibrationError(f"{path}: [gripper] must be a table")
    out: dict[str, float | list[float]] = {}
    for k, v in vals.items():
        at = f"{path}: gripper.{k}"
        if k not in GRIPPER_FIELDS:
            raise CalibrationError(f"{at}: unknown (fields: {', '.join(GRIPPER_FIELDS)})")
        if k in ("kp", "kv"):
            if not _number(v) or v < 0 or (k == "kp" and v == 0):
                raise CalibrationError(f"{at} must be a number {'> 0' if k == 'kp' else '>= 0'}, got {v!r}")
            out[k] = float(v)
        elif k == "forcerange":
            if not (isinstance(v, list) and len(v) == 2 and all(map(_number, v)) and v[0] < v[1]):
                raise CalibrationError(f"{at} must be [lo, hi] with lo < hi, got {v!r}")
            out[k] = [float(x) for x in v]
        else:
            if not (isinstance(v, list) and len(v) == 3 and all(_number(x) and x >= 0 for x in v)):
                raise CalibrationError(f"{at} must be [slide, torsion, roll], 3 numbers >= 0, got {v!r}")
            out[k] = [float(x) for x in v]
    return out
