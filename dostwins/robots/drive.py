"""Joint drive: hands controller targets to the actuators after the calibrated delay, and steps physics.

Targets change only at control steps, so a control step is one or two ``mj_step(nstep=...)`` calls (the
switch to the delayed target may fall inside the period): physics runs at its own rate with no Python
work per substep.
"""

from __future__ import annotations

from collections import deque

import mujoco
import numpy as np

from .binding import RobotBinding


class JointDrive:
    def __init__(self, model: mujoco.MjModel, binding: RobotBinding, delay_s: float = 0.0):
        self.model = model
        self.actuators = np.concatenate([binding.arm_actuators, binding.grip_actuators])
        self.delay_steps = int(round(delay_s / model.opt.timestep))
        self._pending: deque[tuple[int, np.ndarray]] = deque()
        self._step = 0

    def reset(self) -> None:
        self._pending.clear()
        self._step = 0

    def internal_state(self) -> list:
        """Targets issued but not yet applied: [[steps until applied, *controls], ...]."""
        return [[due - self._step, *ctrl.tolist()] for due, ctrl in self._pending]

    def set_internal_state(self, state: list) -> None:
        self._pending = deque((self._step + int(s[0]), np.asarray(s[1:], dtype=np.float64)) for s in state)

    def issue(self, arm_targets: np.ndarray, grip_ctrl: np.ndarray) -> None:
        """Hand new targets to the drive now; they reach the actuators ``delay_steps`` physics steps later."""
        self._pending.append((self._step + self.delay_steps, np.concatenate([arm_targets, grip_ctrl])))

    def run(self, data: mujoco.MjData, arm_targets: np.ndarray, grip_ctrl: np.ndarray, substeps: int) -> None:
        """Issue new targets now and advance physics by ``substeps`` steps."""
        self.issue(arm_targets, grip_ctrl)
        self.advance(data, substeps)

    def advance(self, data: mujoco.MjData, substeps: int) -> None:
        """Advance physics by ``substeps`` steps, each target reaching the actuators when it falls due."""
        self._follow(data, substeps, physics=True)

    def elapse(self, data: mujoco.MjData, substeps: int) -> None:
        """The bookkeeping of :meth:`advance` without the physics: for a world another backend steps
        (``dostwins.sim``), whose device applies the same schedule. Leaves ``data.ctrl`` as :meth:`advance` would."""
        self._follow(data, substeps, physics=False)

    def _follow(self, data: mujoco.MjData, substeps: int, physics: bool) -> None:
        """Walk the schedule ``substeps`` steps: targets due go to the actuators, physics (if ``physics``) runs in
        ``mj_step(nstep=...)`` calls up to the next target that falls due."""
        left = substeps
        while left > 0:
            while self._pending and self._pending[0][0] <= self._step:
                data.ctrl[self.actuators] = self._pending.popleft()[1]
            n = left if not self._pending else min(left, self._pending[0][0] - self._step)
            if physics:
                mujoco.mj_step(self.model, data, nstep=n)
            self._step += n
            left -= n

    def schedule(self) -> tuple[int, list[tuple[int, np.ndarray]]]:
        """(physics steps since reset, [(the step a pending target falls due, its controls), ...])."""
        return self._step, list(self._pending)
