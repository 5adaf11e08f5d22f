"""The controllers of a ``mjwarp`` batch on its device: actions -> the drive's targets, and the controller's state,
for every world in kernels (what :class:`~dostwins.robots.controllers.Controller` computes on the host per world).

- ``joint``: the action's joint positions clipped to the action bounds;
- ``ee_abs``: the tool poses the action names (position, roll-pitch-yaw relative to the arm's home tool
  orientation), solved to joint targets by :class:`~dostwins.sim.device_ik.DeviceIK` from the arm's joint positions;
- ``ee_delta``: the action moves each world's commanded tool pose (kept on the device, pulled back to within the
  controller's ``max_lag`` / ``max_lag_turn`` of the measured pose first, as the host's ``commanded``), then the IK.

Every controller: gripper commands in [0, 1] to their actuators' controls; an action holding NaN or inf is not
applied (the world holds its targets, its commanded poses unchanged) and flags the world. The state: joint positions
(``joint``) or the tool pose in the base frame as x, y, z, roll, pitch, yaw (the ee controllers), then per arm the
gripper opening (the mean of its fingers' fractions between closed and open). Quaternions are (w, x, y, z).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import warp as wp

from .device_ik import DeviceIK, _conj, _qmat, _qmul, _so3_log, floats, ints

if TYPE_CHECKING:
    from .mjwarp import WarpPhysics


@wp.func
def _bad(
    action_in: wp.array2d[float],
    w: int,
) -> int:
    for i in range(action_in.shape[1]):
        if not wp.isfinite(action_in[w, i]):
            return 1
    return 0


@wp.func
def _grips(
    lo: wp.array[float],
    hi: wp.array[float],
    grip_dim: wp.array[int],
    grip_closed: wp.array[float],
    grip_open: wp.array[float],
    action_in: wp.array2d[float],
    targets_out: wp.array2d[float],
    w: int,
) -> None:
    # grip_dim: per gripper actuator (target slots after the arm joints), the action dim of its arm's command
    narm = targets_out.shape[1] - grip_dim.shape[0]
    for k in range(grip_dim.shape[0]):
        i = grip_dim[k]
        g = wp.clamp(wp.clamp(action_in[w, i], lo[i], hi[i]), 0.0, 1.0)
        targets_out[w, narm + k] = grip_closed[k] + g * (grip_open[k] - grip_closed[k])


@wp.func
def _opening(
    finger_start: wp.array[int],
    finger_qpos: wp.array[int],
    finger_closed: wp.array[float],
    finger_open: wp.array[float],
    qpos_in: wp.array2d[float],
    w: int,
    k: int,
) -> float:
    # arm k's gripper opening: its fingers finger_start[k]..finger_start[k + 1]
    total = float(0.0)
    for f in range(finger_start[k], finger_start[k + 1]):
        total += (qpos_in[w, finger_qpos[f]] - finger_closed[f]) / (finger_open[f] - finger_closed[f])
    return wp.clamp(total / float(finger_start[k + 1] - finger_start[k]), 0.0, 1.0)


@wp.func
def _arm_part(
    lo: wp.array[float],
    hi: wp.array[float],
    action_in: wp.array2d[float],
    w: int,
    o: int,
) -> wp.types.vector(length=6, dtype=float):
    # an ee action's arm part (x, y, z and three angles from action dim o), clipped to the bounds
    c = wp.vector(dtype=float, length=6)
    for i in range(6):
        c[i] = wp.clamp(action_in[w, o + i], lo[o + i], hi[o + i])
    return c


@wp.func
def _axis_turn(axis: int, angle: float) -> wp.quat:
    s = wp.sin(0.5 * angle)
    if axis == 0:
        return wp.quat(wp.cos(0.5 * angle), s, 0.0, 0.0)
    if axis == 1:
        return wp.quat(wp.cos(0.5 * angle), 0.0, s, 0.0)
    return wp.quat(wp.cos(0.5 * angle), 0.0, 0.0, s)


@wp.func
def _euler_quat(r: float, p: float, y: float) -> wp.quat:
    # geometry.euler_to_quat: qz(yaw) qy(pitch) qx(roll)
    return _qmul(_axis_turn(2, y), _qmul(_axis_turn(1, p), _axis_turn(0, r)))


@wp.func
def _quat_euler(q: wp.quat) -> wp.vec3:
    # geometry.quat_to_euler (roll, pitch, yaw); at gimbal lock all of it in yaw (float32: within 1e-6 of it)
    m = _qmat(q)
    pitch = wp.asin(wp.clamp(-m[2, 0], -1.0, 1.0))
    if wp.abs(m[2, 0]) < 1.0 - 1e-6:  # the host's 1 - 1e-9 is 1 in float32
        return wp.vec3(wp.atan2(m[2, 1], m[2, 2]), pitch, wp.atan2(m[1, 0], m[0, 0]))
    return wp.vec3(0.0, pitch, wp.atan2(-m[0, 1], m[1, 1]))


@wp.func
def _rotvec_quat(v: wp.vec3) -> wp.quat:
    a = wp.length(v)
    if a < 1e-12:
        return wp.quat(1.0, 0.0, 0.0, 0.0)
    s = wp.sin(0.5 * a) / a
    return wp.quat(wp.cos(0.5 * a), v[0] * s, v[1] * s, v[2] * s)


@wp.func
def _measured(
    site_xpos_in: wp.array2d[wp.vec3],
    site_xquat_in: wp.array2d[wp.quat],
    base_pos: wp.array[wp.vec3],
    base_quat: wp.array[wp.quat],
    w: int,
    s: int,
) -> tuple[wp.vec3, wp.quat]:
    # site s's pose in world w's robot base frame (binding.world_to_base)
    bq = _conj(base_quat[w])
    return wp.transpose(_qmat(base_quat[w])) @ (site_xpos_in[w, s] - base_pos[w]), _qmul(bq, site_xquat_in[w, s])


@wp.kernel
def joint_action_targets(
    # Controller:
    lo: wp.array[float],
    hi: wp.array[float],
    arm_slot: wp.array[int],
    grip_dim: wp.array[int],
    grip_closed: wp.array[float],
    grip_open: wp.array[float],
    # Data in:
    action_in: wp.array2d[float],
    # Data out:
    targets_out: wp.array2d[float],
    bad_out: wp.array[int],
) -> None:
    # arm_slot: per action dim, its arm joint's target slot (-1: a gripper command)
    w = wp.tid()
    bad_out[w] = _bad(action_in, w)
    if bad_out[w] != 0:
        return
    for i in range(action_in.shape[1]):
        s = arm_slot[i]
        if s >= 0:
            targets_out[w, s] = wp.clamp(action_in[w, i], lo[i], hi[i])
    _grips(lo, hi, grip_dim, grip_closed, grip_open, action_in, targets_out, w)


@wp.kernel
def ee_abs_poses(
    # Controller:
    lo: wp.array[float],
    hi: wp.array[float],
    arm_start: wp.array[int],
    ref_quat: wp.array[wp.quat],
    grip_dim: wp.array[int],
    grip_closed: wp.array[float],
    grip_open: wp.array[float],
    # Data in:
    action_in: wp.array2d[float],
    # Data out:
    pos_out: wp.array2d[wp.vec3],
    quat_out: wp.array2d[wp.quat],
    targets_out: wp.array2d[float],
    bad_out: wp.array[int],
) -> None:
    # arm_start: per arm, the action dim its x starts at
    w = wp.tid()
    bad_out[w] = _bad(action_in, w)
    if bad_out[w] != 0:
        return
    for a in range(arm_start.shape[0]):
        c = _arm_part(lo, hi, action_in, w, arm_start[a])
        pos_out[w, a] = wp.vec3(c[0], c[1], c[2])
        quat_out[w, a] = _qmul(ref_quat[a], _euler_quat(c[3], c[4], c[5]))
    _grips(lo, hi, grip_dim, grip_closed, grip_open, action_in, targets_out, w)


@wp.kernel
def ee_delta_poses(
    # Controller:
    lo: wp.array[float],
    hi: wp.array[float],
    arm_start: wp.array[int],
    ref_quat: wp.array[wp.quat],
    site: wp.array[int],
    base_pos: wp.array[wp.vec3],
    base_quat: wp.array[wp.quat],
    max_lag: float,
    max_lag_turn: float,
    grip_dim: wp.array[int],
    grip_closed: wp.array[float],
    grip_open: wp.array[float],
    # Data in:
    action_in: wp.array2d[float],
    site_xpos_in: wp.array2d[wp.vec3],
    site_xquat_in: wp.array2d[wp.quat],
    # Data out:
    cmd_pos_out: wp.array2d[wp.vec3],
    cmd_quat_out: wp.array2d[wp.quat],
    targets_out: wp.array2d[float],
    bad_out: wp.array[int],
) -> None:
    # cmd_pos_out, cmd_quat_out: each world's commanded tool poses, moved by the action (the IK's targets)
    w = wp.tid()
    bad_out[w] = _bad(action_in, w)
    if bad_out[w] != 0:
        return
    for a in range(arm_start.shape[0]):
        mp, mq = _measured(site_xpos_in, site_xquat_in, base_pos, base_quat, w, site[a])
        pos = cmd_pos_out[w, a]
        lag = pos - mp
        n = wp.length(lag)
        if n > max_lag:
            pos = mp + lag * (max_lag / n)
        quat = cmd_quat_out[w, a]
        turn = _so3_log(_qmul(quat, _conj(mq)))
        t = wp.length(turn)
        if t > max_lag_turn:
            quat = _qmul(_rotvec_quat(turn * (max_lag_turn / t)), mq)
        c = _arm_part(lo, hi, action_in, w, arm_start[a])
        ref = ref_quat[a]
        turn_base = _qmul(_qmul(ref, _rotvec_quat(wp.vec3(c[3], c[4], c[5]))), _conj(ref))
        cmd_pos_out[w, a] = pos + wp.vec3(c[0], c[1], c[2])
        cmd_quat_out[w, a] = wp.normalize(_qmul(turn_base, quat))
    _grips(lo, hi, grip_dim, grip_closed, grip_open, action_in, targets_out, w)


@wp.kernel
def arm_positions(
    # Controller:
    arm_qpos: wp.array[int],
    # Data in:
    qpos_in: wp.array2d[float],
    # Out:
    q_out: wp.array2d[float],
) -> None:
    w, j = wp.tid()
    q_out[w, j] = qpos_in[w, arm_qpos[j]]


@wp.kernel
def solved_targets(
    # Data in:
    q_in: wp.array2d[float],
    bad_in: wp.array[int],
    # Data out:
    targets_out: wp.array2d[float],
) -> None:
    # the IK's joint positions into the arm joints' target slots (the first ones), worlds with a valid action
    w, j = wp.tid()
    if bad_in[w] == 0:
        targets_out[w, j] = q_in[w, j]


@wp.kernel
def joint_state(
    # Controller:
    state_qpos: wp.array[int],
    finger_start: wp.array[int],
    finger_qpos: wp.array[int],
    finger_closed: wp.array[float],
    finger_open: wp.array[float],
    # Data in:
    qpos_in: wp.array2d[float],
    # Data out:
    state_out: wp.array2d[float],
) -> None:
    # state_qpos: per state dim, the arm joint's qpos address, or -1 - k for arm k's gripper opening
    w, i = wp.tid()
    a = state_qpos[i]
    if a >= 0:
        state_out[w, i] = qpos_in[w, a]
        return
    state_out[w, i] = _opening(finger_start, finger_qpos, finger_closed, finger_open, qpos_in, w, -1 - a)


@wp.kernel
def ee_state(
    # Controller:
    site: wp.array[int],
    ref_quat: wp.array[wp.quat],
    base_pos: wp.array[wp.vec3],
    base_quat: wp.array[wp.quat],
    finger_start: wp.array[int],
    finger_qpos: wp.array[int],
    finger_closed: wp.array[float],
    finger_open: wp.array[float],
    # Data in:
    qpos_in: wp.array2d[float],
    site_xpos_in: wp.array2d[wp.vec3],
    site_xquat_in: wp.array2d[wp.quat],
    # Data out:
    state_out: wp.array2d[float],
) -> None:
    # per arm: x, y, z, roll, pitch, yaw (relative to the home tool orientation), gripper opening
    w, a = wp.tid()
    p, q = _measured(site_xpos_in, site_xquat_in, base_pos, base_quat, w, site[a])
    rpy = _quat_euler(_qmul(_conj(ref_quat[a]), q))
    for i in range(3):
        state_out[w, 7 * a + i] = p[i]
        state_out[w, 7 * a + 3 + i] = rpy[i]
    state_out[w, 7 * a + 6] = _opening(finger_start, finger_qpos, finger_closed, finger_open, qpos_in, w, a)


class DeviceController:
    """A world batch's controller on the device (its name: the worlds' controller's). :meth:`launch_targets`
    writes the drive's targets (arm joints, then gripper actuators) for the actions, :meth:`launch_state` the
    controller's state; :meth:`reset` reads the reset worlds' host controllers (``ee_delta``'s commanded poses)."""

    def __init__(self, physics: WarpPhysics, ik: DeviceIK | None = None):
        """``ik``: the ee controllers' solver (default: a :class:`DeviceIK` of the worlds' IK on the physics'
        device)."""
        env = physics.worlds[0]
        ctl = env.controller
        self.name = ctl.name
        if self.name not in ("joint", "ee_abs", "ee_delta"):
            raise ValueError(f"DeviceController: no device form of controller {self.name!r}")
        self.physics = physics
        b = env.scene.binding
        lo, hi = ctl.action_bounds()
        per_arm = 6 if self.name != "joint" else None
        arm_slot, arm_start, grip_dim, closed, opened = [], [], [], [], []
        state_qpos, f_start, f_qpos, f_closed, f_open = [], [0], [], [], []
        dim = slot = 0
        for k, a in enumerate(b.arms):
            n = per_arm or a.n
            arm_start.append(dim)
            arm_slot += list(range(slot, slot + n)) + [-1]
            slot += n
            gc, go = np.broadcast_arrays(np.atleast_1d(a.grip_closed), np.atleast_1d(a.grip_open))
            grip_dim += [dim + n] * len(gc)
            closed += gc.tolist()
            opened += go.tolist()
            state_qpos += [int(q) for q in np.atleast_1d(a.qpos)] + [-1 - k]
            fq = np.atleast_1d(a.finger_qpos)
            fc, fo = (np.broadcast_to(np.asarray(v, dtype=np.float64), fq.shape) for v in (a.finger_closed,
                                                                                            a.finger_open))
            f_qpos += fq.tolist()
            f_closed += fc.tolist()
            f_open += fo.tolist()
            f_start.append(len(f_qpos))
            dim += n + 1
        if dim != ctl.action_dim:
            raise ValueError(f"DeviceController: the controller's {ctl.action_dim} action dims do not match the "
                             f"arms' {dim}")
        self.action_dim = dim
        self.state_dim = len(ctl.state_names())
        nworld = physics.nworld
        worlds = physics.worlds
        with wp.ScopedDevice(physics.device):
            f32, i32 = floats, ints
            self.lo, self.hi = f32(lo), f32(hi)
            self.arm_slot, self.arm_start, self.grip_dim = i32(arm_slot), i32(arm_start), i32(grip_dim)
            self.grip_closed, self.grip_open = f32(closed), f32(opened)
            self.state_qpos, self.finger_start, self.finger_qpos = i32(state_qpos), i32(f_start), i32(f_qpos)
            self.finger_closed, self.finger_open = f32(f_closed), f32(f_open)
            self.arm_qpos = i32(np.concatenate([np.atleast_1d(a.qpos) for a in b.arms]))
            self.site = i32([a.site for a in b.arms])
            self.ref_quat = wp.array(np.asarray(ctl.ref_quats, dtype=np.float32), dtype=wp.quat)
            self.base_pos = wp.array(np.array([w.scene.binding.base_pos for w in worlds], np.float32), dtype=wp.vec3)
            self.base_quat = wp.array(np.array([w.scene.binding.base_quat for w in worlds], np.float32),
                                      dtype=wp.quat)
            self.bad = wp.zeros(nworld, dtype=int)  # this step's action held NaN or inf
            if self.name != "joint":
                A, J = len(b.arms), len(self.arm_qpos)
                self.pos, self.quat = wp.zeros((nworld, A), dtype=wp.vec3), wp.zeros((nworld, A), dtype=wp.quat)
                self.q_arm, self.q_solved = wp.zeros((nworld, J), dtype=float), wp.zeros((nworld, J), dtype=float)
        self.ik = ik
        if self.name != "joint" and ik is None:
            self.ik = DeviceIK([w.controller.ik for w in worlds], device=physics.device)
        if self.name == "ee_delta":  # commanded poses from the start (before any reset: the worlds' current poses)
            self.reset(range(nworld))

    def reset(self, ids: Sequence[int]) -> None:
        """The reset worlds ``ids``' controller state from their host controllers (``ee_delta``: commanded
        poses, after ``TwinEnv.reset``)."""
        if self.name != "ee_delta":
            return
        pos, quat = self.pos.numpy(), self.quat.numpy()
        for i in ids:
            w = self.physics.worlds[i]
            c = w.controller
            if not c.internal_state():  # never reset (a batch stepped before its first reset): its poses now
                mujoco.mj_kinematics(w.model, w.data)
                c.reset(w.data)
            poses = np.asarray(c.internal_state(), dtype=np.float32)  # per arm x, y, z, qw, qx, qy, qz
            pos[i], quat[i] = poses[:, :3], poses[:, 3:]
        self.pos.assign(pos)
        self.quat.assign(quat)

    def launch_targets(self, actions: Any, targets: Any) -> None:  # noqa: ANN401 - warp arrays
        """``targets`` (nworld, drive actuators) for ``actions`` (nworld, action_dim); :attr:`bad` flags the worlds
        whose action held NaN or inf (their targets untouched). Launches only."""
        with wp.ScopedDevice(self.physics.device):  # MJWarp's launches follow the current device
            self._launch_targets(actions, targets)

    def _launch_targets(self, actions: Any, targets: Any) -> None:  # noqa: ANN401 - warp arrays
        p = self.physics
        n, dev = p.nworld, p.device
        grips = [self.grip_dim, self.grip_closed, self.grip_open]
        if self.name == "joint":
            wp.launch(joint_action_targets, dim=n, inputs=[self.lo, self.hi, self.arm_slot, *grips, actions],
                      outputs=[targets, self.bad], device=dev)
            return
        if self.name == "ee_abs":
            wp.launch(ee_abs_poses, dim=n, inputs=[self.lo, self.hi, self.arm_start, self.ref_quat, *grips, actions],
                      outputs=[self.pos, self.quat, targets, self.bad], device=dev)
        else:
            c = p.worlds[0].controller
            wp.launch(ee_delta_poses, dim=n,
                      inputs=[self.lo, self.hi, self.arm_start, self.ref_quat, self.site, self.base_pos,
                              self.base_quat, float(c.max_lag), float(c.max_lag_turn), *grips, actions,
                              p.d.site_xpos, p.d.site_xquat],
                      outputs=[self.pos, self.quat, targets, self.bad], device=dev)
        wp.launch(arm_positions, dim=self.q_arm.shape, inputs=[self.arm_qpos, p.d.qpos], outputs=[self.q_arm],
                  device=dev)
        self.ik.launch(self.q_arm, self.pos, self.quat, self.bad, self.q_solved)  # bad actions: no solve
        wp.launch(solved_targets, dim=self.q_solved.shape, inputs=[self.q_solved, self.bad], outputs=[targets],
                  device=dev)

    def launch_state(self, state: Any) -> None:  # noqa: ANN401 - a warp array
        """The controller's state (nworld, state_dim) at the device's current state (kinematics current)."""
        p = self.physics
        fingers = [self.finger_start, self.finger_qpos, self.finger_closed, self.finger_open]
        if self.name == "joint":
            wp.launch(joint_state, dim=(p.nworld, self.state_dim), inputs=[self.state_qpos, *fingers, p.d.qpos],
                      outputs=[state], device=p.device)
            return
        wp.launch(ee_state, dim=(p.nworld, len(self.arm_start)),
                  inputs=[self.site, self.ref_quat, self.base_pos, self.base_quat, *fingers, p.d.qpos,
                          p.d.site_xpos, p.d.site_xquat], outputs=[state], device=p.device)
