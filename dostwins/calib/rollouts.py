"""Replaying logs in the twin, batched: each log is cut into segments; each segment starts from its first row's
measured state and is driven by the logged commands, exactly as the twin's drive
(:class:`~dostwins.robots.drive.JointDrive`) would drive it, for many parameter sets at once
(``mujoco.rollout``, one thread per core).

The drive, as the twin runs it: a command issued at time t reaches the actuators ``delay`` later, held (zero-order)
until the next one; physics steps at the scene's timestep h. So the actuator target during the physics step
[t_s + k h, t_s + (k + 1) h) of a segment starting at t_s is the last command issued at or before t_s + k h - delay
(before the log's first row, the first command: the robot held it). A delay of n whole physics steps is what
``JointDrive`` does with ``delay_s = n h``; a fractional delay n + f (the fit's continuous relaxation) blends
the targets of n and n + 1 steps, (1 - f) and f, so the cost is continuous in the delay.

The initial state of a segment: the arm joints at the measured positions, with the measured velocities when the
log has them (else central differences of the positions); fingers at the measured opening (velocities likewise);
the scene's objects at their nominal poses.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from ..scene.build import Scene
from .logs import JointLog

STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
BATCH = 48  # rollouts per mujoco.rollout call (bounds the state output's memory)


@dataclass
class Segment:
    log: int  # index of its log
    r0: int  # first row (the initial state)
    r1: int  # last row (inclusive)
    x0: np.ndarray  # initial full physics state
    steps: np.ndarray  # float[rows]: physics step index (from t_s) of rows r0+1..r1
    cmd_t0: float  # t_s


def _velocity(q: np.ndarray, t: np.ndarray, r: int) -> np.ndarray:
    lo, hi = max(r - 1, 0), min(r + 1, len(t) - 1)
    return (q[hi] - q[lo]) / (t[hi] - t[lo])


class TwinReplay:
    """The logs' segments in one scene, ready to replay for any parameter sets."""

    def __init__(self, scene: Scene, logs: list[JointLog], segment_s: float = 5.0, max_delay_s: float = 0.2,
                 threads: int | None = None):
        self.scene, self.logs = scene, logs
        m, b = scene.model, scene.binding
        self.h = h = float(m.opt.timestep)
        self.n_arm = logs[0].n_arm
        self.columns = logs[0].names
        self.n_grip = len(self.columns) - self.n_arm
        self.max_delay = int(math.ceil(max_delay_s / h)) + 1
        self.nstate = mujoco.mj_stateSize(m, STATE)
        self.qpos_arm = np.concatenate([a.qpos for a in b.arms])
        self._qpos_idx = 1 + self.qpos_arm  # qpos follows time in the full physics state
        self._fingers = [(1 + a.finger_qpos, a.finger_open, a.finger_closed) for a in b.arms]
        self.threads = threads or os.cpu_count() or 1
        self._datas = [mujoco.MjData(m) for _ in range(self.threads)]
        base = scene.nominal_data()
        self.segments: list[Segment] = []
        for li, log in enumerate(logs):
            if log.n_arm != self.n_arm:
                raise ValueError(f"{log.source}: {log.n_arm} arm joints, the robot has {self.n_arm}")
            self._cut(li, log, segment_s, base)
        self.nstep = int(max(s.steps[-1] for s in self.segments)) + 1
        self._cmd = [self._commands(s) for s in self.segments]

    # ------------------------------------------------------------------------------------------ set-up
    def _cut(self, li: int, log: JointLog, segment_s: float, base: mujoco.MjData) -> None:
        n_seg = max(1, int(log.duration // segment_s))
        bounds = np.searchsorted(log.t, log.t[0] + np.arange(n_seg + 1) * (log.duration / n_seg) - 1e-9)
        bounds[-1] = len(log.t) - 1
        for a, z in zip(bounds[:-1], bounds[1:], strict=True):
            if z - a < 2:
                continue
            self.segments.append(self._segment(li, log, int(a), int(z), base))

    def _segment(self, li: int, log: JointLog, r0: int, r1: int, base: mujoco.MjData) -> Segment:
        m, b = self.scene.model, self.scene.binding
        d = self._datas[0]
        mujoco.mj_resetData(m, d)
        d.qpos[:] = base.qpos
        d.qvel[:] = 0.0
        if log.sim_qpos is not None and log.sim_qpos.shape[1] == m.nq and log.sim_qvel.shape[1] == m.nv:
            d.qpos[:] = log.sim_qpos[r0]  # objects where the recording had them (the robot is set below)
            d.qvel[:] = log.sim_qvel[r0]
        d.qpos[self.qpos_arm] = log.q_meas[r0, :self.n_arm]
        qd = log.qd_meas[r0] if log.qd_meas is not None else _velocity(log.q_meas[:, :self.n_arm], log.t, r0)
        dofs = np.concatenate([a.dof for a in b.arms])
        d.qvel[dofs] = qd
        for i, a in enumerate(b.arms):
            g = log.q_meas[r0, self.n_arm + i] if i < self.n_grip else 1.0
            gd = _velocity(log.q_meas[:, self.n_arm + i], log.t, r0) if i < self.n_grip else 0.0
            d.qpos[a.finger_qpos] = a.finger_closed + g * (a.finger_open - a.finger_closed)
            fdof = np.array([m.jnt_dofadr[np.flatnonzero(m.jnt_qposadr == q)[0]] for q in a.finger_qpos])
            d.qvel[fdof] = gd * (a.finger_open - a.finger_closed)
        d.time = 0.0
        x0 = np.empty(self.nstate)
        mujoco.mj_getState(m, d, x0, STATE)
        steps = (log.t[r0 + 1: r1 + 1] - log.t[r0]) / self.h
        return Segment(li, r0, r1, x0, steps, float(log.t[r0]))

    def _commands(self, s: Segment) -> np.ndarray:
        """Actuator controls of the commands issued at physics steps -max_delay-1 .. nstep-1 of the segment."""
        log, b = self.logs[s.log], self.scene.binding
        j = np.arange(-self.max_delay - 1, self.nstep)
        times = s.cmd_t0 + j * self.h
        idx = np.clip(np.searchsorted(log.t, times + 1e-9 * self.h, side="right") - 1, 0, len(log.t) - 1)
        arm = log.q_cmd[idx, :self.n_arm]
        grips = []
        for i, a in enumerate(b.arms):
            g = np.clip(log.q_cmd[idx, self.n_arm + i], 0, 1) if i < self.n_grip else np.ones(len(idx))
            grips.append(a.grip_closed[None, :] + g[:, None] * (a.grip_open - a.grip_closed)[None, :])
        ctrl = np.zeros((len(idx), self.scene.model.nu))
        ctrl[:, b.arm_actuators] = arm
        ctrl[:, b.grip_actuators] = np.concatenate(grips, axis=1)
        return ctrl

    def control(self, seg: int, delay_steps: float) -> np.ndarray:
        """[nstep, nu] actuator controls of segment ``seg`` under a (possibly fractional) delay."""
        n = int(math.floor(delay_steps))
        f = delay_steps - n
        c = self._cmd[seg]
        off = self.max_delay + 1  # row of step 0
        if not 0 <= n < self.max_delay:
            raise ValueError(f"delay of {delay_steps} steps is beyond the replay's maximum ({self.max_delay - 1})")
        now = c[off - n: off - n + self.nstep]
        if f == 0.0:
            return now
        return (1.0 - f) * now + f * c[off - n - 1: off - n - 1 + self.nstep]

    # ------------------------------------------------------------------------------------------ replay
    def simulate(self, models: list[mujoco.MjModel], delays: list[float], segs: list[int]) -> list[list[np.ndarray]]:
        """For each (model, delay) pair, for each segment in ``segs``: the predicted columns [rows, J] (arm joints,
        then gripper openings) at the segment's rows r0+1..r1."""
        jobs = [(p, s) for p in range(len(models)) for s in segs]
        out: list[list[np.ndarray]] = [[None] * len(segs) for _ in models]  # type: ignore[list-item]
        for start in range(0, len(jobs), BATCH):
            chunk = jobs[start: start + BATCH]
            ms = [models[p] for p, _s in chunk]
            x0 = np.stack([self.segments[s].x0 for _p, s in chunk])
            ctrl = np.stack([self.control(s, delays[p]) for p, s in chunk])
            state, _ = mj_rollout.rollout(ms, self._datas, x0, ctrl, persistent_pool=True)
            for (p, s), st in zip(chunk, state, strict=True):
                out[p][segs.index(s)] = self._columns(self.segments[s], st)
        return out

    def _columns(self, seg: Segment, st: np.ndarray) -> np.ndarray:
        """The predicted measured columns at the segment's rows, from the rollout's states (state[k] is after
        step k + 1), linearly interpolated between physics steps for rows that fall between them."""
        full = np.concatenate([seg.x0[None], st], axis=0)
        k = seg.steps
        k0 = np.clip(np.floor(k + 1e-9).astype(np.int64), 0, len(full) - 1)
        w = np.clip(k - k0, 0.0, 1.0)[:, None]
        k1 = np.clip(k0 + 1, 0, len(full) - 1)
        rows = full[k0] * (1 - w) + full[k1] * w if np.any(w > 1e-9) else full[k0]
        cols = [rows[:, self._qpos_idx]]
        for i, (idx, op, cl) in enumerate(self._fingers):
            if i < self.n_grip:
                frac = (rows[:, idx] - cl) / (op - cl)
                cols.append(np.clip(frac.mean(axis=1), 0.0, 1.0)[:, None])
        return np.concatenate(cols, axis=1)

    def measured(self, seg: int) -> np.ndarray:
        s = self.segments[seg]
        return self.logs[s.log].q_meas[s.r0 + 1: s.r1 + 1]

    def times(self, seg: int) -> np.ndarray:
        s = self.segments[seg]
        return self.logs[s.log].t[s.r0 + 1: s.r1 + 1]
