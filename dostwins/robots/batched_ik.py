"""Differential IK for many worlds at once: :meth:`RobotIK.solve` of each world, as arrays over the worlds.

Each iteration of :meth:`~dostwins.robots.ik.RobotIK.solve` solves mink's QP (``mink.solve_ik``): per arm a frame task
(the tool's pose error as a body twist, ``log(T_frame^-1 T_target)``, and its Jacobian ``-jlog(T_target^-1 T_frame)
J_body``, weighted by the task's costs, with its Levenberg-Marquardt term), a posture task towards home, the global
damping, and the joint limits (``ConfigurationLimit``) as inequalities. Here the worlds' kinematics and Jacobians come
from MuJoCo per world (each world's own robot model and data, the IK's), the tasks' errors, Jacobians and the QP's
matrices are batched, and the QP is solved in closed form (its unconstrained minimum, ``H dq = -c``): where that
minimum keeps every joint within its limit it is the QP's solution; where a limit binds, the QP with its bounds is
solved for that world and iteration by active sets (mink's own QP solver, daqp, if they do not settle). Each world
stops iterating when its tools are within tolerance, as the lone solve does, so the joint positions equal
:meth:`RobotIK.solve`'s to float rounding (to daqp's tolerance where a limit binds).
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np

from .ik import RobotIK

EPS = 1e-10  # mink's get_epsilon for float64: below it the Lie group maps take their series forms
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_MUL_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_MUL_SIGN = np.array([[1.0, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]])


def supports(ik: RobotIK) -> bool:
    """Whether :class:`BatchedIK` solves this IK (hinge and slide joints only: positions add as velocities do)."""
    return bool(np.isin(ik.model.jnt_type, (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)).all())


class BatchedIK:
    """The IK of every world (``iks``: one :class:`RobotIK` per world, of one robot), solved together."""

    def __init__(self, iks: Sequence[RobotIK]):
        self.iks = list(iks)
        ik = self.iks[0]
        if not supports(ik):
            raise ValueError(f"BatchedIK: robot {ik.robot.name!r} has joints other than hinges and slides")
        m = ik.model
        self.nv = m.nv
        self.sites = [m.site(a.ee_site).id for a in ik.robot.arms]
        self.frame_cost = np.stack([t.cost for t in ik.tasks])  # (A, 6)
        self.frame_gain = np.array([t.gain for t in ik.tasks])
        self.frame_lm = np.array([t.lm_damping for t in ik.tasks])
        self.posture_cost, self.posture_gain = ik.posture.cost.copy(), ik.posture.gain
        self.posture_lm = ik.posture.lm_damping
        self.home = ik.q_home.copy()
        self.damping = ik.damping
        (limit,) = ik.limits
        self.limited, self.limit_gain = np.asarray(limit.indices, dtype=np.int64), limit.gain
        self.lower, self.upper = limit.lower[self.limited], limit.upper[self.limited]
        # dofs that move no tool (the fingers): only the posture task and the damping see them, so they change nothing
        # of the arms' solution, and their limits need no QP (their positions here may differ from mink's)
        chain = set()
        for s in self.sites:
            b = int(m.site_bodyid[s])
            while b > 0:
                chain.add(b)
                b = int(m.body_parentid[b])
        moving = np.isin(m.dof_bodyid, sorted(chain))
        self.apart = np.isin(self.limited, np.flatnonzero(~moving))  # of the limited dofs
        self.arm_q = np.concatenate(ik._qpos)  # the arm joints' positions in the IK model's configuration
        self.qp_solved = 0  # row iterations where a limit bound (the QP with its bounds solved; for benchmarks)

    def solve(self, q_arms: np.ndarray, pos: np.ndarray, quat: np.ndarray, worlds: Sequence[int] | None = None,
              iterations: int = 20, dt: float = 0.05, tol_pos: float = 5e-4, tol_rot: float = 5e-3) -> np.ndarray:
        """(n, joints) arm joint positions reaching the targets ``pos`` (n, A, 3), ``quat`` (n, A, 4) (base frame)
        from ``q_arms`` (n, joints), row i by the IK of world ``worlds[i]`` (default: row w by world w): what each
        world's :meth:`RobotIK.solve` returns."""
        rows_of = list(range(len(q_arms)) if worlds is None else worlds)
        if len(set(rows_of)) != len(rows_of):
            raise ValueError(f"BatchedIK.solve: worlds {rows_of} name a world twice (one row per world)")
        self._rows = [self.iks[w] for w in rows_of]
        q = np.tile(self.home, (len(q_arms), 1))
        q[:, self.arm_q] = q_arms
        target = np.concatenate([np.asarray(quat, np.float64), np.asarray(pos, np.float64)], axis=-1)  # (n, A, 7)
        rows = np.arange(len(q))  # rows still iterating
        frames = self._kinematics(rows, q)
        err = _rminus(target, frames)
        for _ in range(iterations):
            q[rows] = q[rows] + self._velocity(rows, q, target, frames, err, dt) * dt  # as mink integrates
            frames = self._kinematics(rows, q)
            err = _rminus(target[rows], frames)
            near = ((_norm(err[..., :3]) < tol_pos) & (_norm(err[..., 3:]) < tol_rot)).all(-1)
            rows, frames, err = rows[~near], frames[~near], err[~near]
            if not len(rows):
                break
        return q[:, self.arm_q]

    def _kinematics(self, rows: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Each row's IK model at ``q[r]``: its tools' poses (n, A, wxyz + xyz), as mink reads them."""
        out = np.empty((len(rows), len(self.sites), 7))
        for i, r in enumerate(rows):
            c = self._rows[r].configuration
            c.data.qpos[:] = q[r]
            mujoco.mj_kinematics(c.model, c.data)
            mujoco.mj_comPos(c.model, c.data)
            for a, s in enumerate(self.sites):
                mujoco.mju_mat2Quat(out[i, a, :4], c.data.site_xmat[s])
                out[i, a, 4:] = c.data.site_xpos[s]
        return out

    def _jacobians(self, rows: np.ndarray) -> np.ndarray:
        """(n, A, 6, nv): the tools' Jacobians in their own frames (mink's ``get_frame_jacobian``)."""
        out = np.empty((len(rows), len(self.sites), 6, self.nv))
        for i, r in enumerate(rows):
            c = self._rows[r].configuration
            for a, s in enumerate(self.sites):
                mujoco.mj_jacSite(c.model, c.data, out[i, a, :3], out[i, a, 3:], s)
                R = c.data.site_xmat[s].reshape(3, 3)
                out[i, a, :3], out[i, a, 3:] = R.T @ out[i, a, :3], R.T @ out[i, a, 3:]
        return out

    def _velocity(self, rows: np.ndarray, q: np.ndarray, target: np.ndarray, frames: np.ndarray, err: np.ndarray,
                  dt: float) -> np.ndarray:
        """(n, nv): mink's velocity (the QP's displacement / ``dt``) for each row of ``rows``."""
        n, A = len(rows), len(self.sites)
        jac = -_jlog(_compose(_inverse(target[rows]), frames)) @ self._jacobians(rows)  # (n, A, 6, nv)
        we = self.frame_cost * (-self.frame_gain[:, None] * err)  # (n, A, 6)
        wj = self.frame_cost[..., None] * jac
        mu = (self.frame_lm * (we * we).sum(-1)).sum(-1)  # (n,)
        pe = self.posture_cost * (-self.posture_gain * (q[rows] - self.home))  # (n, nv)
        mu = mu + self.posture_lm * (pe * pe).sum(-1)
        Wj = np.concatenate([wj.reshape(n, 6 * A, self.nv), np.broadcast_to(np.diag(self.posture_cost),
                                                                           (n, self.nv, self.nv))], axis=1)
        e = np.concatenate([we.reshape(n, 6 * A), pe], axis=1)  # the tasks' weighted errors and Jacobians, stacked
        H = np.swapaxes(Wj, 1, 2) @ Wj
        H[:, np.arange(self.nv), np.arange(self.nv)] += (self.damping + mu)[:, None]
        c = -(e[:, None, :] @ Wj)[:, 0]
        dq = np.linalg.solve(H, -c[..., None])[..., 0]
        ql = q[rows][:, self.limited]
        hi, lo = self.limit_gain * (self.upper - ql), -self.limit_gain * (ql - self.lower)
        d = dq[:, self.limited]
        binds = ((d > hi) | (d < lo))[:, ~self.apart].any(-1)
        vel = dq / dt
        for i in np.flatnonzero(binds):  # a limit binds: the QP with its bounds, for this row and iteration
            box = _bounded_minimum(H[i], c[i], self.limited, lo[i], hi[i])
            vel[i] = box / dt if box is not None else self._qp(int(rows[i]), target[rows[i]], dt)
            self.qp_solved += 1
        return vel

    def _qp(self, r: int, target: np.ndarray, dt: float) -> np.ndarray:
        """mink's velocity for row ``r`` at its current configuration (as :meth:`RobotIK.solve` asks for it)."""
        ik = self._rows[r]
        for task, t in zip(ik.tasks, target, strict=True):
            task.set_target(mink.SE3(wxyz_xyz=np.array(t)))
        return mink.solve_ik(ik.configuration, [*ik.tasks, ik.posture], dt, solver="daqp", damping=ik.damping,
                             limits=ik.limits)


def _bounded_minimum(H: np.ndarray, c: np.ndarray, limited: np.ndarray, lo: np.ndarray, hi: np.ndarray
                     ) -> np.ndarray | None:
    """The minimum of ``dq H dq / 2 + c dq`` with ``lo <= dq[limited] <= hi`` (H positive definite: one minimum, the
    one mink's QP solver finds), by active sets: the bounds the free minimum crosses are held, those whose
    multiplier has the wrong sign let go, until neither happens. None if that does not settle."""
    n = len(c)
    low, high = np.full(n, -np.inf), np.full(n, np.inf)
    low[limited], high[limited] = lo, hi
    held = np.zeros(n, np.int8)  # -1 at the lower bound, +1 at the upper, 0 free
    for _ in range(4 * n):
        free = held == 0
        dq = np.where(held < 0, low, np.where(held > 0, high, 0.0))
        if free.any():
            dq[free] = np.linalg.solve(H[np.ix_(free, free)], -(c[free] + H[np.ix_(free, ~free)] @ dq[~free]))
        over, under = free & (dq > high), free & (dq < low)
        if over.any() or under.any():
            held[over], held[under] = 1, -1
            continue
        g = H @ dq + c  # at a held bound the objective must want to go further out
        wrong = ((held > 0) & (g > 0)) | ((held < 0) & (g < 0))
        if not wrong.any():
            return dq
        held[wrong] = 0
    return None


# ---------------------------------------------------------------------------------------------- SE(3), batched
# poses as (..., 7) wxyz + xyz, twists as (..., 6) linear + angular: mink's conventions and formulas (mink.lie)
def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(-1))


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[..., _MUL_INDEX] * _MUL_SIGN) @ b[..., None])[..., 0]


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` (..., 3) rotated by unit quaternions ``q`` (..., 4)."""
    return _qmul(_qmul(q, np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)), q * _CONJ)[..., 1:]


def _inverse(T: np.ndarray) -> np.ndarray:
    qi = T[..., :4] * _CONJ
    return np.concatenate([qi, _rotate(qi, -T[..., 4:])], axis=-1)


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b``."""
    return np.concatenate([_qmul(a[..., :4], b[..., :4]), _rotate(a[..., :4], b[..., 4:]) + a[..., 4:]], axis=-1)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(v, -1, 0)
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(v.shape[:-1] + (3, 3))


def _so3_log(q: np.ndarray) -> np.ndarray:
    q = q * np.sign(q[..., :1])
    s = _norm(q[..., 1:])
    axis = q[..., 1:] / np.where(s < EPS, 1.0, s)[..., None]
    return np.where((s < EPS)[..., None], 0.0, 2 * np.arctan2(s, q[..., 0])[..., None] * axis)


def _log(T: np.ndarray) -> np.ndarray:
    omega = _so3_log(T[..., :4])
    t2 = (omega * omega).sum(-1)
    theta = np.sqrt(t2)
    S = _skew(omega)
    half = 0.5 * theta
    small = t2 < EPS
    k = np.where(small, 1 / 12.0, (1.0 - 0.5 * theta * np.cos(half) / np.where(small, 1.0, np.sin(half)))
                 / np.where(small, 1.0, t2))
    vinv = np.eye(3) - 0.5 * S + k[..., None, None] * (S @ S)
    return np.concatenate([(vinv @ T[..., 4:, None])[..., 0], omega], axis=-1)


def _rminus(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``log(b^-1 a)``: mink's ``a.minus(b)`` (a frame task's error, a = target, b = frame)."""
    return _log(_compose(_inverse(b), a))


def _so3_ljacinv(w: np.ndarray) -> np.ndarray:
    t2 = (w * w).sum(-1)
    theta = np.sqrt(t2)
    small = theta < EPS
    safe_t2, safe = np.where(small, 1.0, t2), np.where(small, 1.0, theta)
    beta = np.where(small, (1.0 / 12.0) * (1.0 + t2 / 60.0 * (1.0 + t2 / 42.0 * (1.0 + t2 / 40.0))),
                    (1.0 / safe_t2) * (1.0 - safe * np.sin(safe) / (2.0 * (1.0 - np.cos(safe)))))
    outer = w[..., :, None] * w[..., None, :] - t2[..., None, None] * np.eye(3)
    return np.eye(3) + beta[..., None, None] * outer - 0.5 * _skew(w)


def _q_block(c: np.ndarray) -> np.ndarray:
    """mink's ``_getQ``: the coupling block of SE(3)'s left Jacobian."""
    t2 = (c[..., 3:] ** 2).sum(-1)
    theta = np.sqrt(t2)
    small = t2 < EPS
    th, st2 = np.where(small, 1.0, theta), np.where(small, 1.0, t2)
    t4 = st2 * st2
    s, co = np.sin(th), np.cos(th)
    B = np.where(small, 1 / 6.0 + t2 / 120.0, (th - s) / (st2 * th))
    C = np.where(small, -1 / 24.0 + t2 / 720.0, (1.0 - 0.5 * st2 - co) / t4)
    D = np.where(small, -1 / 60.0, (2.0 * th - 3.0 * s + th * co) / (2.0 * t4 * th))
    V, W = _skew(c[..., :3]), _skew(c[..., 3:])
    VW = V @ W
    WV = np.swapaxes(VW, -1, -2)
    WVW, VWW = WV @ W, VW @ W
    b = lambda x: x[..., None, None]  # noqa: E731
    return 0.5 * V + b(B) * (WV + VW + WVW) - b(C) * (VWW - np.swapaxes(VWW, -1, -2) - 3.0 * WVW) \
        + b(D) * (WVW @ W + W @ WVW)


def _jlog(T: np.ndarray) -> np.ndarray:
    """(..., 6, 6): mink's ``T.jlog()``, the right Jacobian inverse at ``log T`` (= the left one at ``-log T``)."""
    x = -_log(T)
    with np.errstate(divide="ignore", invalid="ignore"):  # turns too small for the formulas: replaced below
        Jinv = _so3_ljacinv(x[..., 3:])
        out = np.zeros(x.shape[:-1] + (6, 6))
        out[..., :3, :3] = out[..., 3:, 3:] = Jinv
        out[..., :3, 3:] = -Jinv @ _q_block(x) @ Jinv
    small = (x[..., 3:] ** 2).sum(-1) < EPS
    return np.where(small[..., None, None], np.eye(6), out)
