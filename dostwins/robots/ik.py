"""Differential inverse kinematics with mink, on a model of the robot alone (targets in its base frame)."""

from __future__ import annotations

import mink
import numpy as np

from .spec import RobotSpec


class RobotIK:
    """Solve for arm joint positions that put each arm's tool centre point at a target pose.

    The IK model is the robot compiled on its own (base at the origin), so objects in the scene never
    enter the problem and targets are in the robot's base frame. A weak posture task towards the home
    pose keeps redundant arms (the Panda's 7th joint) away from odd configurations.
    """

    def __init__(self, robot: RobotSpec, posture_cost: float | None = None, damping: float = 1e-3):
        if posture_cost is None:  # only redundant arms need the pull home; it biases 6-DoF solutions
            posture_cost = 1e-2 if max(len(a.joints) for a in robot.arms) > 6 else 1e-4
        spec = robot.build()
        self.model = spec.compile()
        self.robot = robot
        self.configuration = mink.Configuration(self.model)
        self.damping = damping
        self.tasks = [mink.FrameTask(arm.ee_site, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
                      for arm in robot.arms]
        self.posture = mink.PostureTask(self.model, cost=posture_cost)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self._qpos = [np.array([self.model.jnt_qposadr[self.model.joint(j).id] for j in arm.joints])
                      for arm in robot.arms]
        q_home = self.model.qpos0.copy()
        for idx, arm in zip(self._qpos, robot.arms, strict=True):
            q_home[idx] = arm.home
        self.q_home = q_home
        self.posture.set_target(q_home)

    def _full_q(self, q_arms: np.ndarray) -> np.ndarray:
        """The IK model's configuration with the arms at ``q_arms`` (fingers and the rest at home)."""
        q = self.q_home.copy()
        i = 0
        for idx in self._qpos:
            q[idx] = q_arms[i: i + len(idx)]
            i += len(idx)
        return q

    def arm_q(self, q_full: np.ndarray) -> np.ndarray:
        return np.concatenate([q_full[idx] for idx in self._qpos])

    def solve(self, q_arms: np.ndarray, targets: list[tuple[np.ndarray, np.ndarray]], iterations: int = 20,
              dt: float = 0.05, tol_pos: float = 5e-4, tol_rot: float = 5e-3) -> np.ndarray:
        """Arm joint positions reaching ``targets`` [(xyz, wxyz) per arm, base frame], starting at ``q_arms``.

        Returns the best joint positions found within ``iterations`` steps (the target may be out of reach)."""
        self.configuration.update(self._full_q(q_arms))
        for task, (pos, quat) in zip(self.tasks, targets, strict=True):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(np.asarray(quat, dtype=np.float64)),
                                                                   np.asarray(pos, dtype=np.float64)))
        tasks = [*self.tasks, self.posture]
        for _ in range(iterations):
            vel = mink.solve_ik(self.configuration, tasks, dt, solver="daqp", damping=self.damping,
                                limits=self.limits)
            self.configuration.integrate_inplace(vel, dt)
            err = [t.compute_error(self.configuration) for t in self.tasks]
            if all(np.linalg.norm(e[:3]) < tol_pos and np.linalg.norm(e[3:]) < tol_rot for e in err):
                break
        return self.arm_q(self.configuration.q)

    def forward(self, q_arms: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Tool centre point poses (base frame) of each arm at ``q_arms``."""
        self.configuration.update(self._full_q(q_arms))
        out = []
        for arm in self.robot.arms:
            T = self.configuration.get_transform_frame_to_world(arm.ee_site, "site")
            out.append((np.asarray(T.translation()), np.asarray(T.rotation().wxyz)))
        return out
