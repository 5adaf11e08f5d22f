"""Playing a trajectory on a robot whose "robot" is the twin: the commanded targets go through the twin's drive
(:class:`~dostwins.robots.drive.JointDrive`, the calibration's delay, gains and joint terms) one controller tick
per row, and the log records each tick's command and measured joints, as a real controller's log would. Tests
and the bench record "real" logs this way from a perturbed cell (:mod:`dostwins.calib.perturb`); a lab can
dry-run a trajectory before its robot plays it (``dostwins excite --record``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..robots.drive import JointDrive
from ..scene.build import Scene
from .excite import Trajectory
from .logs import JointLog

SETTLE_S = 0.5  # the robot holds the first command this long before the log starts (it starts at rest)


def record_log(traj: Trajectory, scene: Scene, noise_std: float = 0.0, velocity_noise_std: float = 0.0,
               seed: int = 0, settle_s: float = SETTLE_S) -> JointLog:
    """The log of ``traj`` played on ``scene``'s robot (its calibration applied): row k holds t_k, the command
    issued at t_k and the joints measured at t_k, just before it; ``noise_std`` (rad; gripper: opening) and
    ``velocity_noise_std`` (rad/s) add seeded Gaussian measurement noise."""
    m, b = scene.model, scene.binding
    h = m.opt.timestep
    dt = float(np.median(np.diff(traj.t)))
    substeps = int(round(dt / h))
    if substeps < 1 or abs(substeps * h - dt) > 1e-9:
        raise ValueError(f"{traj.info.get('source', 'trajectory')}: its step {dt} s is not a whole number of the "
                         f"twin's physics steps ({h} s)")
    n_arm = traj.n_arm
    grip_cols = traj.q_cmd[:, n_arm:]
    grip = grip_cols if grip_cols.shape[1] else np.ones((len(traj.t), len(b.arms)))
    d = scene.nominal_data()
    b.set_home(d, traj.q_cmd[0, :n_arm], gripper=float(grip[0].mean()))
    drive = JointDrive(m, b, scene.calibration.delay_s)
    first = b.gripper_ctrl(grip[0])
    settle = int(round(settle_s / h))
    if settle:
        drive.run(d, traj.q_cmd[0, :n_arm], first, settle)
    rng = np.random.default_rng(seed)
    T = len(traj.t)
    q_meas = np.empty((T, n_arm + grip_cols.shape[1]))
    qd = np.empty((T, n_arm))
    for k in range(T):
        q_meas[k, :n_arm] = b.joint_positions(d)
        for i in range(grip_cols.shape[1]):
            q_meas[k, n_arm + i] = b.gripper_opening(d, i)
        qd[k] = np.concatenate([d.qvel[a.dof] for a in b.arms])
        drive.run(d, traj.q_cmd[k, :n_arm], b.gripper_ctrl(grip[k]), substeps)
    if noise_std:
        q_meas = q_meas + rng.normal(0.0, noise_std, q_meas.shape)
    if velocity_noise_std:
        qd = qd + rng.normal(0.0, velocity_noise_std, qd.shape)
    mujoco.mj_forward(m, d)
    return JointLog(traj.t - traj.t[0], traj.q_cmd.copy(), q_meas, list(traj.names),
                    f"<{traj.info.get('robot', scene.robot.name)} played in {scene.spec.name}>", n_arm, qd)
