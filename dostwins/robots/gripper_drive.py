"""A robot's gripper drive in a compiled model, in the terms of a calibration file's ``[gripper]`` table.

Every gripper actuator of the shipped robots is a position servo: force = kp * (target - length) - kv * velocity,
clamped to its force range, on a finger joint (ALOHA, WidowX) or a tendon coupling the fingers (Panda,
Robotiq 2F-85), with target = (gainprm[0] * ctrl + biasprm[0]) / kp the model's map from a command to a finger
position (the Panda's ctrl 0..255 is 0..0.04 m). A calibrated ``kp`` rescales that map with it, so a command
still means the same finger position; ``kv`` replaces the damping; ``forcerange`` = [lo, hi] limits the force
(N, or N m for a hinge). ``finger_friction`` is [slide, torsion, roll] of the collision geoms of the finger
bodies (``GripperSpec.finger_bodies``). A contact takes the coefficients of the geom with the higher priority,
else the larger of its two geoms' (MuJoCo's rule); the Robotiq's pads have priority, so theirs decide. One
table drives every gripper of the robot (both ALOHA hands).
"""

from __future__ import annotations

import mujoco
import numpy as np

from .spec import ROBOT_PREFIX, RobotSpec

GRIPPER_FIELDS = ("kp", "kv", "forcerange", "finger_friction")


def gripper_actuators(model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> np.ndarray:
    """Ids of every gripper actuator of the robot, arm by arm."""
    return np.array([model.actuator(prefix + a).id for arm in robot.arms for a in arm.gripper.actuators], np.int64)


def finger_geoms(model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> np.ndarray:
    """Ids of the collision geoms of every finger body of the robot (what touches a gripped object)."""
    bodies = []
    for arm in robot.arms:
        g = arm.gripper
        if g.finger_bodies:
            bodies += [model.body(prefix + b).id for b in g.finger_bodies]
        else:
            bodies += [int(model.jnt_bodyid[model.joint(prefix + j).id]) for j in g.finger_joints]
    collide = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return np.concatenate([np.flatnonzero((model.geom_bodyid == b) & collide) for b in bodies]).astype(np.int64)


def apply_gripper(model: mujoco.MjModel, robot: RobotSpec, values: dict, prefix: str = ROBOT_PREFIX) -> None:
    """Write checked ``[gripper]`` values into a compiled model (in place); ValueError names an actuator that
    is not a position servo."""
    for a in gripper_actuators(model, robot, prefix):
        if "kp" in values:
            old = -float(model.actuator_biasprm[a, 1])
            if (model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                    or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE or old <= 0):
                raise ValueError(f"actuator {model.actuator(a).name!r} is not a position servo: kp does not apply")
            scale = float(values["kp"]) / old
            model.actuator_gainprm[a, 0] *= scale
            model.actuator_biasprm[a, 0] *= scale
            model.actuator_biasprm[a, 1] = -float(values["kp"])
        if "kv" in values:
            model.actuator_biasprm[a, 2] = -float(values["kv"])
        if "forcerange" in values:
            model.actuator_forcelimited[a] = 1
            model.actuator_forcerange[a] = values["forcerange"]
    if "finger_friction" in values:
        model.geom_friction[finger_geoms(model, robot, prefix)] = values["finger_friction"]


def read_gripper(model: mujoco.MjModel, robot: RobotSpec, prefix: str = ROBOT_PREFIX) -> dict:
    """The ``[gripper]`` values the model holds now: those of the first gripper actuator and finger geom (the
    shipped robots' actuators are alike, their finger geoms too but for the Robotiq's pads, 0.7 and 0.6); no
    forcerange when the force is not limited."""
    a = int(gripper_actuators(model, robot, prefix)[0])
    out: dict = {"kp": -float(model.actuator_biasprm[a, 1]) + 0.0, "kv": -float(model.actuator_biasprm[a, 2]) + 0.0}
    if model.actuator_forcelimited[a]:
        out["forcerange"] = [float(x) for x in model.actuator_forcerange[a]]
    geoms = finger_geoms(model, robot, prefix)
    if len(geoms):
        out["finger_friction"] = [float(x) for x in model.geom_friction[geoms[0]]]
    return out
