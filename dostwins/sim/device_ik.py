"""Differential IK of every world on a Warp device: the iterations of :meth:`RobotIK.solve` as kernels.

    ik = DeviceIK([w.controller.ik for w in batch.worlds])   # one RobotIK per world, one robot
    q = ik.solve(q_arms, pos, quat)                          # host arrays in and out, as BatchedIK.solve
    ik.launch(q_in, pos, quat, skip, q_out)                  # warp arrays on the device: launches only

Each iteration is the one :class:`~dostwins.robots.batched_ik.BatchedIK` computes on the host, mink's QP: per arm a
frame task (the tool's pose error ``log(T_frame^-1 T_target)`` and its Jacobian ``-jlog(T_target^-1 T_frame)
J_body``, weighted by the task's costs, with its Levenberg-Marquardt term), the posture task towards home, the global
damping, the joint limits as bounds on the step. The IK model's kinematics and Jacobians come from MuJoCo Warp
(``kinematics``, ``com_pos``, ``jac``) on a model of the robot alone with one world per row; one thread per world then
builds the QP's matrix, solves its unconstrained minimum by Cholesky and, where a limit binds, its bounded minimum by
active sets (the steps mink's QP solver would take; where those do not settle in ``4 nv`` rounds, by projected
coordinate descent, and the world is counted in :attr:`DeviceIK.unsettled`). A world stops when its tools are
within tolerance, as the lone solve does; the launches are the same every call (capturable as a graph). Float32
throughout: the joint positions agree with the host solve's to the tolerances the tests state, not bit for bit.
Quaternions are (w, x, y, z), MuJoCo's order, as MJWarp holds them in its ``wp.quat`` arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import warp as wp

if TYPE_CHECKING:
    from ..robots.ik import RobotIK

SMALL_TURN = wp.constant(1e-10)  # below this squared turn mink's jlog is the identity (its float64 epsilon); mirrored
DESCENT_SWEEPS = wp.constant(200)  # coordinate descent sweeps where active sets do not settle
SIGN_TOL = wp.constant(1e-6)  # a held bound's multiplier counts as of the wrong sign beyond this (float32 noise)
SERIES_BELOW = wp.constant(0.25)  # squared angle under which SE(3) coefficients take their series (float32)


@wp.func
def _skew(v: wp.vec3) -> wp.mat33:
    return wp.mat33(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)


@wp.func
def _half_cot(t2: float) -> float:
    # (1 - (theta / 2) cot(theta / 2)) / theta^2: V^-1's coefficient of S^2 and the SO(3) left Jacobian inverse's beta
    if t2 < SERIES_BELOW:
        return 1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 / 1209600.0))
    th = wp.sqrt(t2)
    return (1.0 - 0.5 * th * wp.cos(0.5 * th) / wp.sin(0.5 * th)) / t2


# quaternion helpers of our own: MJWarp has the same (w, x, y, z) ones in its private _src.math module
@wp.func
def _qmul(a: wp.quat, b: wp.quat) -> wp.quat:
    # Hamilton product of quaternions in MuJoCo's order (w, x, y, z), as MJWarp holds them
    return wp.quat(a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                   a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                   a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                   a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


@wp.func
def _conj(q: wp.quat) -> wp.quat:
    return wp.quat(q[0], -q[1], -q[2], -q[3])


@wp.func
def _qmat(q: wp.quat) -> wp.mat33:
    # the rotation matrix of a unit quaternion (w, x, y, z)
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    return wp.mat33(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
                    2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
                    2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@wp.func
def _so3_log(q: wp.quat) -> wp.vec3:
    # the rotation vector of a unit quaternion (w, x, y, z)
    v = wp.vec3(q[1], q[2], q[3])
    w = q[0]
    if w < 0.0:
        v = -v
        w = -w
    s = wp.length(v)
    if s < 1e-7:
        return v * (2.0 / w)
    return v * (2.0 * wp.atan2(s, w) / s)


@wp.func
def _se3_log(q: wp.quat, p: wp.vec3) -> tuple[wp.vec3, wp.vec3]:
    # the twist (linear, angular) of the pose (q, p)
    omega = _so3_log(q)
    S = _skew(omega)
    vinv = wp.identity(3, dtype=float) - 0.5 * S + _half_cot(wp.dot(omega, omega)) * (S @ S)
    return vinv @ p, omega


@wp.func
def _ljacinv(w: wp.vec3) -> wp.mat33:
    # SO(3)'s left Jacobian inverse at w
    t2 = wp.dot(w, w)
    return wp.identity(3, dtype=float) + _half_cot(t2) * (wp.outer(w, w) - t2 * wp.identity(3, dtype=float)) \
        - 0.5 * _skew(w)


@wp.func
def _q_block(v: wp.vec3, w: wp.vec3) -> wp.mat33:
    # the coupling block of SE(3)'s left Jacobian at the twist (v, w)
    t2 = wp.dot(w, w)
    B = float(0.0)
    C = float(0.0)
    D = float(0.0)
    if t2 < SERIES_BELOW:
        B = 1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 * (1.0 / 5040.0 - t2 * (1.0 / 362880.0 - t2 / 39916800.0)))
        C = -1.0 / 24.0 + t2 * (1.0 / 720.0 - t2 * (1.0 / 40320.0 - t2 * (1.0 / 3628800.0 - t2 / 479001600.0)))
        D = 1.0 / 120.0 - t2 * (1.0 / 2520.0 - t2 * (1.0 / 120960.0 - t2 * (1.0 / 9979200.0 - t2 / 1245404160.0)))
    else:
        th = wp.sqrt(t2)
        s = wp.sin(th)
        c = wp.cos(th)
        B = (th - s) / (t2 * th)
        C = (1.0 - 0.5 * t2 - c) / (t2 * t2)
        D = (2.0 * th - 3.0 * s + th * c) / (2.0 * t2 * t2 * th)
    V = _skew(v)
    W = _skew(w)
    VW = V @ W
    WV = wp.transpose(VW)
    WVW = WV @ W
    VWW = VW @ W
    return 0.5 * V + B * (WV + VW + WVW) - C * (VWW - wp.transpose(VWW) - 3.0 * WVW) + D * (WVW @ W + W @ WVW)


@wp.func
def _cholesky_solve(
    M: wp.array3d[float],
    b: wp.array2d[float],
    x: wp.array2d[float],
    w: int,
    n: int,
) -> None:
    # x[w] = M[w]^-1 b[w], M[w] (positive definite) overwritten by its lower Cholesky factor
    for j in range(n):
        s = float(M[w, j, j])
        for k in range(j):
            s -= M[w, j, k] * M[w, j, k]
        d = wp.sqrt(wp.max(s, 1e-30))
        M[w, j, j] = d
        for i in range(j + 1, n):
            t = float(M[w, i, j])
            for k in range(j):
                t -= M[w, i, k] * M[w, j, k]
            M[w, i, j] = t / d
    for i in range(n):
        t = float(b[w, i])
        for k in range(i):
            t -= M[w, i, k] * x[w, k]
        x[w, i] = t / M[w, i, i]
    for r in range(n):
        i = n - 1 - r
        t = float(x[w, i])
        for k in range(i + 1, n):
            t -= M[w, k, i] * x[w, k]
        x[w, i] = t / M[w, i, i]


@wp.func
def _bounded_minimum(
    H: wp.array3d[float],
    rhs: wp.array2d[float],
    low: wp.array2d[float],
    high: wp.array2d[float],
    M: wp.array3d[float],
    b: wp.array2d[float],
    held: wp.array2d[int],
    x: wp.array2d[float],
    w: int,
    n: int,
) -> int:
    # x[w] = argmin dq H dq / 2 - rhs dq within low <= dq <= high, by active sets (held: -1 lower, +1 upper, 0 free);
    # 1 when that settled, 0 if not
    for i in range(n):
        held[w, i] = 0
    for _round in range(4 * n):
        for i in range(n):  # the free dofs' system with the held ones at their bounds
            xi = float(0.0)
            if held[w, i] < 0:
                xi = low[w, i]
            elif held[w, i] > 0:
                xi = high[w, i]
            x[w, i] = xi
        for i in range(n):
            if held[w, i] != 0:
                b[w, i] = x[w, i]
                for j in range(n):
                    M[w, i, j] = 0.0
                M[w, i, i] = 1.0
            else:
                t = float(rhs[w, i])
                for j in range(n):
                    if held[w, j] != 0:
                        t -= H[w, i, j] * x[w, j]
                        M[w, i, j] = 0.0
                    else:
                        M[w, i, j] = H[w, i, j]
                b[w, i] = t
        _cholesky_solve(M, b, x, w, n)
        crossed = int(0)
        for i in range(n):
            if held[w, i] == 0:
                if x[w, i] > high[w, i]:
                    held[w, i] = 1
                    crossed = 1
                elif x[w, i] < low[w, i]:
                    held[w, i] = -1
                    crossed = 1
        if crossed == 0:
            wrong = int(0)
            for i in range(n):  # at a held bound the objective must want to go further out
                if held[w, i] != 0:
                    g = -rhs[w, i]
                    for j in range(n):
                        g += H[w, i, j] * x[w, j]
                    if (held[w, i] > 0 and g > SIGN_TOL) or (held[w, i] < 0 and g < -SIGN_TOL):
                        held[w, i] = 0
                        wrong = 1
            if wrong == 0:
                return 1
    return 0


@wp.func
def _descend(
    H: wp.array3d[float],
    rhs: wp.array2d[float],
    low: wp.array2d[float],
    high: wp.array2d[float],
    x: wp.array2d[float],
    w: int,
    n: int,
) -> None:
    # the same bounded minimum by projected coordinate descent from x clipped into the bounds (converges for a
    # positive definite H): where active sets cycle
    for i in range(n):
        x[w, i] = wp.clamp(x[w, i], low[w, i], high[w, i])
    for _sweep in range(DESCENT_SWEEPS):
        for i in range(n):
            g = -rhs[w, i]
            for j in range(n):
                g += H[w, i, j] * x[w, j]
            x[w, i] = wp.clamp(x[w, i] - g / H[w, i, i], low[w, i], high[w, i])


@wp.kernel
def ik_begin(
    # IK:
    home: wp.array[float],
    arm_q: wp.array[int],
    # In:
    q_in: wp.array2d[float],
    skip_in: wp.array[int],
    # Data out:
    qpos_out: wp.array2d[float],
    done_out: wp.array[int],
) -> None:
    w = wp.tid()
    for i in range(home.shape[0]):
        qpos_out[w, i] = home[i]
    for j in range(arm_q.shape[0]):
        qpos_out[w, arm_q[j]] = q_in[w, j]
    done_out[w] = int(skip_in[w] != 0)


@wp.kernel
def ik_site_points(
    # IK:
    site: wp.array[int],
    # Data in:
    site_xpos_in: wp.array2d[wp.vec3],
    # Out:
    point_out: wp.array2d[wp.vec3],
) -> None:
    a, w = wp.tid()
    point_out[a, w] = site_xpos_in[w, site[a]]


@wp.kernel
def ik_iterate(
    # IK:
    site: wp.array[int],
    cost: wp.array2d[float],
    gain: wp.array[float],
    lm: wp.array[float],
    posture_cost: wp.array[float],
    posture_gain: float,
    posture_lm: float,
    home: wp.array[float],
    damping: float,
    limited: wp.array[int],
    apart: wp.array[int],
    lower: wp.array[float],
    upper: wp.array[float],
    limit_gain: float,
    tol_pos: float,
    tol_rot: float,
    check: int,
    # Data in:
    site_xpos_in: wp.array2d[wp.vec3],
    site_xquat_in: wp.array2d[wp.quat],
    jacp_in: wp.array4d[float],
    jacr_in: wp.array4d[float],
    target_pos_in: wp.array2d[wp.vec3],
    target_quat_in: wp.array2d[wp.quat],
    # Scratch:
    wj: wp.array3d[float],
    we: wp.array2d[float],
    H: wp.array3d[float],
    M: wp.array3d[float],
    rhs: wp.array2d[float],
    b: wp.array2d[float],
    dq: wp.array2d[float],
    low: wp.array2d[float],
    high: wp.array2d[float],
    held: wp.array2d[int],
    # Data out:
    qpos_out: wp.array2d[float],
    done_out: wp.array[int],
    unsettled_out: wp.array[int],
) -> None:
    w = wp.tid()
    if done_out[w] != 0:
        return
    nv = home.shape[0]
    near = int(1)
    mu = float(0.0)
    for a in range(site.shape[0]):  # the frame tasks: weighted errors and Jacobians
        qf = site_xquat_in[w, site[a]]
        RfT = wp.transpose(_qmat(qf))
        lin, ang = _se3_log(_qmul(_conj(qf), target_quat_in[w, a]),
                            RfT @ (target_pos_in[w, a] - site_xpos_in[w, site[a]]))
        if wp.length(lin) >= tol_pos or wp.length(ang) >= tol_rot:
            near = 0
        J = wp.identity(3, dtype=float)
        K = wp.mat33(0.0)
        if wp.dot(ang, ang) >= SMALL_TURN:
            J = _ljacinv(ang)
            K = -(J @ _q_block(lin, ang) @ J)
        for r in range(6):
            e = float(0.0)
            if r < 3:
                e = lin[r]
            else:
                e = ang[r - 3]
            v = cost[a, r] * (-gain[a] * e)
            we[w, 6 * a + r] = v
            mu += lm[a] * v * v
        for j in range(nv):
            jl = RfT @ wp.vec3(jacp_in[a, w, 0, j], jacp_in[a, w, 1, j], jacp_in[a, w, 2, j])
            ja = RfT @ wp.vec3(jacr_in[a, w, 0, j], jacr_in[a, w, 1, j], jacr_in[a, w, 2, j])
            cl = -(J @ jl + K @ ja)
            ca = -(J @ ja)
            for r in range(3):
                wj[w, 6 * a + r, j] = cost[a, r] * cl[r]
                wj[w, 6 * a + 3 + r, j] = cost[a, 3 + r] * ca[r]
    if check != 0 and near != 0:
        done_out[w] = 1
        return
    for i in range(nv):  # the posture task
        pe = posture_cost[i] * (-posture_gain * (qpos_out[w, i] - home[i]))
        mu += posture_lm * pe * pe
        rhs[w, i] = posture_cost[i] * pe
    nrow = 6 * site.shape[0]
    for i in range(nv):
        t = float(rhs[w, i])
        for r in range(nrow):
            t += wj[w, r, i] * we[w, r]
        rhs[w, i] = t
        for j in range(i, nv):
            h = float(0.0)
            for r in range(nrow):
                h += wj[w, r, i] * wj[w, r, j]
            if i == j:
                h += posture_cost[i] * posture_cost[i] + damping + mu
            H[w, i, j] = h
            H[w, j, i] = h
    for i in range(nv):
        low[w, i] = -1e30
        high[w, i] = 1e30
        for j in range(nv):
            M[w, i, j] = H[w, i, j]
    _cholesky_solve(M, rhs, dq, w, nv)
    binds = int(0)
    for k in range(limited.shape[0]):
        i = limited[k]
        high[w, i] = limit_gain * (upper[k] - qpos_out[w, i])
        low[w, i] = -limit_gain * (qpos_out[w, i] - lower[k])
        if apart[k] == 0 and (dq[w, i] > high[w, i] or dq[w, i] < low[w, i]):
            binds = 1
    if binds != 0:
        if _bounded_minimum(H, rhs, low, high, M, b, held, dq, w, nv) == 0:
            _descend(H, rhs, low, high, dq, w, nv)
            wp.atomic_add(unsettled_out, 0, 1)
    for i in range(nv):
        qpos_out[w, i] = qpos_out[w, i] + dq[w, i]


@wp.kernel
def ik_end(
    # IK:
    arm_q: wp.array[int],
    # Data in:
    qpos_in: wp.array2d[float],
    # Out:
    q_out: wp.array2d[float],
) -> None:
    w, j = wp.tid()
    q_out[w, j] = qpos_in[w, arm_q[j]]


def floats(v: Any) -> wp.array:  # noqa: ANN401 - numbers
    """A float32 warp array of ``v`` on the current device."""
    return wp.array(np.asarray(v, dtype=np.float32), dtype=float)


def ints(v: Any) -> wp.array:  # noqa: ANN401 - numbers
    """An int32 warp array of ``v`` on the current device."""
    return wp.array(np.asarray(v, dtype=np.int32), dtype=int)


class DeviceIK:
    def __init__(self, iks: Sequence[RobotIK], device: Any = None, iterations: int = 20,  # noqa: ANN401
                 tol_pos: float = 5e-4, tol_rot: float = 5e-3):
        """The IK of every world (``iks``: one :class:`RobotIK` per world, of one robot) on the Warp ``device``
        (default: the mjwarp backend's). ``iterations``, ``tol_pos``, ``tol_rot``: as :meth:`RobotIK.solve`'s."""
        import mujoco_warp as mjw

        from ..robots.batched_ik import BatchedIK
        from .mjwarp import default_device, differing_fields

        host = BatchedIK(iks)  # the IK's costs, gains, limits and dofs, read once (the host solve's own)
        ik = host.iks[0]
        if iterations < 1:
            raise ValueError(f"DeviceIK.iterations must be >= 1, got {iterations}")
        for other in host.iks[1:]:
            if not (np.array_equal(other.q_home, ik.q_home) and np.array_equal(other.model.jnt_range,
                                                                               ik.model.jnt_range)):
                raise ValueError(f"DeviceIK: the worlds' IK of robot {ik.robot.name!r} differ in home or joint limits")
        self._mjw = mjw
        self.device = wp.get_device(device or default_device())
        self.nworld, self.iterations = len(host.iks), int(iterations)
        self.tol_pos, self.tol_rot = float(tol_pos), float(tol_rot)
        self.host = host
        n, nv, A = self.nworld, host.nv, len(host.sites)
        self.njoint = len(host.arm_q)
        m = ik.model
        with wp.ScopedDevice(self.device):
            batched = differing_fields([x.model for x in host.iks])
            self.m = mjw.put_model(m, batch_sizes={f: n for f in batched})
            self.d = mjw.put_data(m, mujoco.MjData(m), nworld=n, nconmax=1, njmax=1)  # kinematics only
            f32, i32 = floats, ints
            self.site, self.arm_q = i32(host.sites), i32(host.arm_q)
            self.cost, self.gain, self.lm = f32(host.frame_cost), f32(host.frame_gain), f32(host.frame_lm)
            self.posture_cost, self.home = f32(host.posture_cost), f32(host.home)
            self.limited, self.apart = i32(host.limited), i32(host.apart)
            self.lower, self.upper = f32(host.lower), f32(host.upper)
            self.bodies = wp.array(np.repeat(m.site_bodyid[host.sites].astype(np.int32)[:, None], n, 1), dtype=int)
            self.points = wp.zeros((A, n), dtype=wp.vec3)
            self.jacp, self.jacr = wp.zeros((A, n, 3, nv), dtype=float), wp.zeros((A, n, 3, nv), dtype=float)
            self.wj, self.we = wp.zeros((n, 6 * A, nv), dtype=float), wp.zeros((n, 6 * A), dtype=float)
            self.H, self.M = wp.zeros((n, nv, nv), dtype=float), wp.zeros((n, nv, nv), dtype=float)
            self.rhs, self.b, self.dq, self.low, self.high = (wp.zeros((n, nv), dtype=float) for _ in range(5))
            self.held = wp.zeros((n, nv), dtype=int)
            self.done = wp.zeros(n, dtype=int)
            self.unsettled = wp.zeros(1, dtype=int)  # row iterations whose active sets did not settle, summed

    def launch(self, q_in: Any, pos: Any, quat: Any, skip: Any, q_out: Any) -> None:  # noqa: ANN401 - warp arrays
        """Solve the worlds but those with ``skip`` (nworld,) int != 0 from ``q_in`` (nworld, joints) to the tool poses
        ``pos`` (nworld, arms) vec3 and ``quat`` (nworld, arms) quat (w, x, y, z; base frame) into ``q_out``
        (nworld, joints); skipped worlds get ``q_in``. Launches only (capturable)."""
        with wp.ScopedDevice(self.device):  # MJWarp's launches follow the current device
            self._launch(q_in, pos, quat, skip, q_out)

    def _launch(self, q_in: Any, pos: Any, quat: Any, skip: Any, q_out: Any) -> None:  # noqa: ANN401
        mjw, m, d, dev, h = self._mjw, self.m, self.d, self.device, self.host
        n = self.nworld
        wp.launch(ik_begin, dim=n, inputs=[self.home, self.arm_q, q_in, skip], outputs=[d.qpos, self.done],
                  device=dev)
        for k in range(self.iterations):
            mjw.kinematics(m, d)
            mjw.com_pos(m, d)
            wp.launch(ik_site_points, dim=(len(h.sites), n), inputs=[self.site, d.site_xpos], outputs=[self.points],
                      device=dev)
            for a in range(len(h.sites)):
                mjw.jac(m, d, self.jacp[a], self.jacr[a], self.points[a], self.bodies[a])
            wp.launch(ik_iterate, dim=n,
                      inputs=[self.site, self.cost, self.gain, self.lm, self.posture_cost, float(h.posture_gain),
                              float(h.posture_lm), self.home, float(h.damping), self.limited, self.apart, self.lower,
                              self.upper, float(h.limit_gain), self.tol_pos, self.tol_rot, int(k > 0), d.site_xpos,
                              d.site_xquat, self.jacp, self.jacr, pos, quat, self.wj, self.we, self.H, self.M,
                              self.rhs, self.b, self.dq, self.low, self.high, self.held],
                      outputs=[d.qpos, self.done, self.unsettled], device=dev)
        wp.launch(ik_end, dim=(n, self.njoint), inputs=[self.arm_q, d.qpos], outputs=[q_out], device=dev)

    def solve(self, q_arms: np.ndarray, pos: np.ndarray, quat: np.ndarray, worlds: Sequence[int] | None = None
              ) -> np.ndarray:
        """(n, joints) arm joint positions reaching ``pos`` (n, arms, 3), ``quat`` (n, arms, 4: w, x, y, z; base
        frame) from ``q_arms`` (n, joints), row i in world ``worlds[i]`` (default: row w in world w): what
        :meth:`BatchedIK.solve` returns, on the device."""
        q_arms = np.asarray(q_arms, dtype=np.float32)
        rows = np.arange(len(q_arms)) if worlds is None else np.asarray(worlds, dtype=np.int64)
        if len(set(rows.tolist())) != len(rows):
            raise ValueError(f"DeviceIK.solve: worlds {rows.tolist()} name a world twice (one row per world)")
        n, A = self.nworld, len(self.host.sites)
        q = np.zeros((n, self.njoint), np.float32)
        p = np.zeros((n, A, 3), np.float32)
        wxyz = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, A, 1))
        skip = np.ones(n, np.int32)
        q[rows], p[rows], skip[rows] = q_arms, pos, 0
        wxyz[rows] = quat
        with wp.ScopedDevice(self.device):
            out = wp.zeros((n, self.njoint), dtype=float)
            self.launch(wp.array(q, dtype=float), wp.array(p, dtype=wp.vec3), wp.array(wxyz, dtype=wp.quat),
                        wp.array(skip, dtype=int), out)
            return out.numpy()[rows].astype(np.float64)
