"""A "real cell" for trying calibration without a robot: the twin's drive with its parameters drawn from a seeded
distribution around the nominal ones. Tests and the bench record logs from such a cell
(:func:`dostwins.calib.playback.record_log`) and check that calibration finds the drawn values; a lab can use it
to dry-run the whole procedure (``dostwins excite --record LOG --perturb SEED``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..robots.calibration import Calibration
from ..scene.build import Scene


@dataclass(frozen=True)
class PerturbRanges:
    """Uniform ranges of the drawn parameters."""

    gain: tuple[float, float] = (0.6, 1.4)  # kp and kv of every arm joint: factors of the nominal values
    damping: tuple[float, float] = (0.6, 1.4)  # factor of the nominal passive damping
    armature: tuple[float, float] = (0.6, 1.4)  # factor of the nominal armature
    # dry friction (N m): this fraction of the joint actuator's force limit (the nominal models have none)
    frictionloss: tuple[float, float] = (0.005, 0.02)
    delay_s: tuple[float, float] = (0.02, 0.06)  # rounded to the physics step (what the twin's drive can do)
    gripper: tuple[float, float] = (0.6, 1.4)  # the gripper drive's kp and kv: factors of the nominal values


def perturbed_calibration(scene: Scene, seed: int, ranges: PerturbRanges = PerturbRanges()) -> Calibration:
    """Every arm joint's kp, kv, damping, armature and friction loss, the gripper's kp and kv, and the delay,
    drawn around the values ``scene``'s model holds (its calibration applied). Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    m, robot = scene.model, scene.robot
    nominal = Calibration.read(m, robot)
    joints = {}
    for arm in robot.arms:
        for jname, aname in zip(arm.joints, arm.actuators, strict=True):
            v = nominal.joints[jname]
            aid = m.actuator("robot/" + aname).id
            fmax = float(np.max(np.abs(m.actuator_forcerange[aid]))) if m.actuator_forcelimited[aid] else \
                0.05 * v["kp"]
            joints[jname] = {"kp": v["kp"] * rng.uniform(*ranges.gain), "kv": v["kv"] * rng.uniform(*ranges.gain),
                             "damping": v["damping"] * rng.uniform(*ranges.damping),
                             "armature": v["armature"] * rng.uniform(*ranges.armature),
                             "frictionloss": fmax * rng.uniform(*ranges.frictionloss)}
    h = m.opt.timestep
    delay = round(rng.uniform(*ranges.delay_s) / h) * h
    gripper = {k: nominal.gripper[k] * rng.uniform(*ranges.gripper) for k in ("kp", "kv")}
    gripper.update({k: v for k, v in nominal.gripper.items() if k not in gripper})
    return Calibration(robot=robot.name, delay_s=round(delay, 9), joints=joints, gripper=gripper,
                       source=f"<perturbed {robot.name}, seed {seed}>")
