"""The scripted experts of a batch of twins as one computation: numpy over the worlds.

    experts = ExpertBatch(batch.worlds)
    experts.begin(w)                                   # world w starts an episode: its task's plan
    actions, failed = experts.act([0, 1, 2])           # {world: action}, {world: exception}

Each world's plan is its task's (:meth:`TwinEnv.expert`, a :class:`~dostwins.tasks.expert.Expert`): the queue of
segments, whose targets are computed from that world's state when a segment starts
(:meth:`~dostwins.tasks.expert.Expert.next_plan`, per world, once per segment). Everything done every step is
arrays over the worlds: where each world is in its segment (step, length, start and goal poses, gripper commands,
the pose it holds), the eased path poses (lerp and slerp), the tools' measured poses, and the action the controller
takes for the targets (``ee_abs``: the pose with Euler angles relative to home; ``ee_delta``: the clipped step from
the commanded pose; ``joint``: the differential IK's solutions, every world's solved together by
:class:`~dostwins.robots.batched_ik.BatchedIK`). The actions equal a lone expert's (:meth:`Expert.act`) to float
rounding. A controller without a batched form (or a robot whose IK ``BatchedIK`` does not take) is asked per world
(``action_for``), the rest still batched.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..robots.batched_ik import BatchedIK, supports
from .expert import Expert, SegmentPlan, smoothstep

if TYPE_CHECKING:
    from ..env import TwinEnv

CONJ = np.array([1.0, -1.0, -1.0, -1.0])
MIN_NORM = 1e-15  # MuJoCo's mjMINVAL: a vector shorter than this has no direction (mju_normalize3)


class ExpertBatch:
    """The experts of ``envs`` (the worlds of one :class:`~dostwins.sim.TwinBatch`: one task, robot and
    controller), stepped together. :meth:`begin` a world's episode after its reset, then :meth:`act` every step."""

    def __init__(self, envs: Sequence[TwinEnv]):
        self.envs = list(envs)
        first = self.envs[0]
        W, A = len(self.envs), len(first.scene.binding.arms)
        self.sites = np.array([a.site for a in first.scene.binding.arms])
        self.base_pos = np.stack([e.scene.binding.base_pos for e in self.envs])  # (W, 3)
        self.base_rot = np.stack([e.scene.binding.base_rot for e in self.envs])  # (W, 3, 3)
        self.base_conj = np.stack([e.scene.binding.base_quat for e in self.envs]) * CONJ  # (W, 4)
        self.ref_quats = np.stack([np.stack(e.controller.ref_quats) for e in self.envs])  # (W, A, 4) home tools
        self.ref_conj = self.ref_quats * CONJ
        self.experts: list[Expert | None] = [None] * W
        self.active = np.zeros(W, bool)  # on a segment's path (else holding)
        self.planned = np.zeros(W, bool)  # every segment of the plan taken (holding the last target from now on)
        self.k = np.zeros(W, np.int64)  # the path step taken next
        self.steps = np.ones(W, np.int64)  # the eased steps of the segment
        self.length = np.zeros(W, np.int64)  # steps + hold
        self.start_p, self.goal_p, self.hold_p = (np.zeros((W, A, 3)) for _ in range(3))
        self.start_q, self.goal_q, self.hold_q = (np.tile([1.0, 0, 0, 0], (W, A, 1)) for _ in range(3))
        # the segment's slerp, fixed when it starts: the goal on the start's side, the angle, its sine, whether the
        # two are close enough to lerp
        self.near = np.ones((W, A), bool)
        self.theta, self.sin_theta = np.zeros((W, A)), np.ones((W, A))
        self.held = np.zeros(W, bool)  # hold_p/hold_q are set (a target was given before)
        self.grips = np.ones((W, A))
        self._actions: Callable[[ExpertBatch, list[int]], np.ndarray] | None = _BATCHED.get(first.controller.name)
        self._ik: BatchedIK | None = None  # the joint controller's: every world's IK
        if first.controller.name == "joint" and not supports(first.controller.ik):
            self._actions = None  # a robot whose IK BatchedIK does not take: each world's own

    def begin(self, world: int) -> None:
        """World ``world`` starts an episode (it was reset): its task's plan, from the start."""
        self.experts[world] = self.envs[world].expert()
        self.active[world] = self.held[world] = self.planned[world] = False
        self.k[world] = self.length[world] = 0
        self.grips[world] = 1.0

    def act(self, worlds: Sequence[int]) -> tuple[dict[int, np.ndarray], dict[int, Exception]]:
        """Every world's next action ({world: action}, as :meth:`Expert.act` gives it) and the worlds whose own
        plan raised ({world: exception}; a segment's targets are that world's task's code)."""
        failed: dict[int, Exception] = {}
        acting = np.zeros(len(self.envs), bool)
        acting[list(worlds)] = True
        for w in np.flatnonzero(acting & ~self.planned & (~self.active | (self.k >= self.length))):  # the next segment
            self.active[w] = False
            try:
                plan = self.experts[w].next_plan()
            except Exception as e:  # noqa: BLE001 - one world's task code: that world's failure
                failed[int(w)] = e
                acting[w] = False
                continue
            if plan is not None:
                self._start(int(w), plan)
            else:
                self.planned[w] = True
        on = acting & self.active
        if on.any():  # on a path: the eased pose of this step (computed for every world, kept for those)
            u = smoothstep(np.minimum(self.k + 1, self.steps) / self.steps)[:, None]
            self.hold_p[on] = (self.start_p + (self.goal_p - self.start_p) * u[..., None])[on]
            self.hold_q[on] = self._slerp(u)[on]
            self.k += on
            self.held |= on
        fresh = acting & ~self.held  # nothing planned, ever: where the tools are
        if fresh.any():
            ids = np.flatnonzero(fresh)
            self.hold_p[ids], self.hold_q[ids] = self.tool_poses(ids)
            self.held |= fresh
        ids = [int(w) for w in np.flatnonzero(acting)]
        if not ids:
            return {}, failed
        return dict(zip(ids, self._controller_actions(ids), strict=True)), failed

    def _start(self, w: int, plan: SegmentPlan) -> None:
        for a, ((sp, sq), (gp, gq)) in enumerate(zip(plan.starts, plan.goals, strict=True)):
            d = float(np.dot(sq, gq))  # the slerp's constants, as the lone expert's _slerp computes them
            if d < 0:  # the shorter way round
                gq, d = -gq, -d
            self.start_p[w, a], self.start_q[w, a], self.goal_p[w, a], self.goal_q[w, a] = sp, sq, gp, gq
            self.near[w, a] = d > 0.9995
            self.theta[w, a] = 0.0 if self.near[w, a] else math.acos(d)
            self.sin_theta[w, a] = 1.0 if self.near[w, a] else math.sin(self.theta[w, a])
        self.steps[w], self.length[w], self.k[w] = plan.steps, plan.steps + plan.hold, 0
        self.grips[w] = plan.grips
        self.active[w] = True

    def _slerp(self, u: np.ndarray) -> np.ndarray:
        """(W, A, 4): every world's segment slerp at fractions ``u`` (W, 1), as the lone expert's ``_slerp``
        (linear and renormalized where start and goal are within 0.9995)."""
        a, b, th = self.start_q, self.goal_q, self.theta
        far = (np.sin((1 - u) * th)[..., None] * a + np.sin(u * th)[..., None] * b) / self.sin_theta[..., None]
        lin = a + u[..., None] * (b - a)
        lin = lin / _norm(lin)[..., None]
        return np.where(self.near[..., None], lin, far)

    def tool_poses(self, ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """The tool centre points of worlds ``ids`` in their robot's base frame: (xyz (n, A, 3), wxyz (n, A, 4))."""
        xpos = np.stack([self.envs[w].data.site_xpos[self.sites] for w in ids])
        xmat = np.stack([self.envs[w].data.site_xmat[self.sites] for w in ids])
        pos = ((xpos - self.base_pos[ids, None])[..., None, :] @ self.base_rot[ids, None])[..., 0, :]
        return pos, quat_mul(self.base_conj[ids, None], mat_to_quat(xmat))

    def _controller_actions(self, ids: list[int]) -> np.ndarray:
        """(n, action_dim) float32: the controller's actions driving the tools of worlds ``ids`` to their targets."""
        if self._actions is not None:
            return self._actions(self, ids)
        out = []  # a controller without a batched form: each world's own
        for w in ids:
            env = self.envs[w]
            targets = list(zip(self.hold_p[w], self.hold_q[w], strict=True))
            out.append(env.controller.action_for(env.data, targets, list(self.grips[w])))
        return np.stack(out)


def _pack(parts: np.ndarray, grips: np.ndarray) -> np.ndarray:
    """(n, A, k) arm parts and (n, A) gripper commands -> (n, A * (k + 1)) float32 actions, arm by arm."""
    return np.concatenate([parts, grips[..., None]], axis=-1).reshape(len(parts), -1).astype(np.float32)


def _ee_abs(batch: ExpertBatch, ids: list[int]) -> np.ndarray:
    """``EEAbsoluteController.action_for``: each tool's target xyz and its Euler angles relative to home."""
    rel = quat_mul(batch.ref_conj, batch.hold_q)  # every world's: cheaper than picking rows first
    return _pack(np.concatenate([batch.hold_p, quat_to_euler(rel)], axis=-1), batch.grips)[ids]


def _ee_delta(batch: ExpertBatch, ids: list[int]) -> np.ndarray:
    """``EEDeltaController.action_for``: the step from the commanded pose (pulled to within its lags of the
    measured one) towards each target, at most ``max_step`` and ``max_turn``, the turn about the home tool axes."""
    c = batch.envs[ids[0]].controller
    for w in ids:
        env = batch.envs[w]
        if not env.controller._targets:  # as EEDeltaController.commanded: the measured pose until told otherwise
            env.controller.reset(env.data)
    cmd = np.empty((len(ids), batch.hold_p.shape[1], 7))  # the commanded poses (n, A, xyz + wxyz)
    for i, w in enumerate(ids):
        for a, (p, q) in enumerate(batch.envs[w].controller._targets):
            cmd[i, a, :3], cmd[i, a, 3:] = p, q
    pos, quat = cmd[..., :3], cmd[..., 3:]
    mpos, mquat = batch.tool_poses(ids)
    lag = pos - mpos
    pos = np.where(_longer(lag, c.max_lag), mpos + _clipped(lag, c.max_lag), pos)
    turn = quat_to_rotvec(quat_mul(quat, mquat * CONJ))
    quat = np.where(_longer(turn, c.max_lag_turn), quat_mul(rotvec_to_quat(_clipped(turn, c.max_lag_turn)), mquat),
                    quat)
    d = batch.hold_p[ids] - pos
    d = np.where(_longer(d, c.max_step), _clipped(d, c.max_step), d)
    ref = batch.ref_quats[ids]
    r = quat_to_rotvec(quat_mul(quat_mul(batch.ref_conj[ids], quat_mul(batch.hold_q[ids], quat * CONJ)), ref))
    r = np.where(_longer(r, c.max_turn), _clipped(r, c.max_turn), r)
    return _pack(np.concatenate([d, r], axis=-1), batch.grips[ids])


def _joint(batch: ExpertBatch, ids: list[int]) -> np.ndarray:
    """``JointPositionController.action_for``: the arm joint positions each world's IK solves for its targets (all
    worlds' :meth:`RobotIK.solve` at once, :class:`~dostwins.robots.batched_ik.BatchedIK`), arm by arm with the
    gripper commands."""
    if batch._ik is None:
        batch._ik = BatchedIK([e.controller.ik for e in batch.envs])
    arms = batch.envs[ids[0]].scene.binding.arms
    q_arms = np.stack([batch.envs[w].scene.binding.joint_positions(batch.envs[w].data) for w in ids])
    q = batch._ik.solve(q_arms, batch.hold_p[ids], batch.hold_q[ids], worlds=ids)
    parts, i = [], 0
    for a, arm in enumerate(arms):
        parts += [q[:, i: i + arm.n], batch.grips[ids, a: a + 1]]
        i += arm.n
    return np.concatenate(parts, axis=1).astype(np.float32)


_BATCHED = {"ee_abs": _ee_abs, "ee_delta": _ee_delta, "joint": _joint}  # controllers with a batched action_for


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(-1))


def _longer(v: np.ndarray, limit: float) -> np.ndarray:
    """(..., 1): whether each vector of ``v`` (..., 3) is longer than ``limit``."""
    return (_norm(v) > limit)[..., None]


def _clipped(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled to length ``limit`` (where it is longer: the other rows are not used)."""
    n = _norm(v)
    return v * (limit / np.where(n > limit, n, limit))[..., None]


# ---------------------------------------------------------------------------------------------- rotations, batched
# a * b = L(a) b with L(a)[i, j] = SIGN[i, j] * a[INDEX[i, j]] (the Hamilton product as one matrix product)
_MUL_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_MUL_SIGN = np.array([[1.0, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]])
# MuJoCo's mju_quat2Mat: each entry of the rotation matrix (row-major) a sum of products q_i q_j (as 16 coefficients)
_MAT_OF_PRODUCTS = np.zeros((16, 9))
for _entry, _terms in enumerate([((0, 0, 1), (1, 1, 1), (2, 2, -1), (3, 3, -1)), ((1, 2, 2), (0, 3, -2)),
                                 ((1, 3, 2), (0, 2, 2)), ((1, 2, 2), (0, 3, 2)),
                                 ((0, 0, 1), (1, 1, -1), (2, 2, 1), (3, 3, -1)), ((2, 3, 2), (0, 1, -2)),
                                 ((1, 3, 2), (0, 2, -2)), ((2, 3, 2), (0, 1, 2)),
                                 ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, 1))]):
    for _i, _j, _c in _terms:
        _MAT_OF_PRODUCTS[4 * _i + _j, _entry] = _c


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of wxyz quaternions (..., 4), broadcast over the leading dims."""
    return ((a[..., _MUL_INDEX] * _MUL_SIGN) @ np.asarray(b, dtype=np.float64)[..., None])[..., 0]


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 9), row-major, of unit quaternions (..., 4), by MuJoCo's ``mju_quat2Mat`` formulas."""
    return (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,)) @ _MAT_OF_PRODUCTS


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """wxyz quaternions (..., 4) of rotation matrices given as (..., 9) rows, by MuJoCo's ``mju_mat2Quat``
    (the largest component first, then normalized)."""
    m = np.asarray(m, dtype=np.float64)
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = np.moveaxis(m, -1, 0)
    trace = m0 + m4 + m8
    if (trace > 0).all():  # w largest everywhere (a tool turned by less than 90 degrees from upright)
        w = 0.5 * np.sqrt(1 + trace)
        q = np.stack([w, m7 - m5, m2 - m6, m3 - m1], axis=-1)
        q[..., 1:] *= (0.25 / w)[..., None]
        return q * (1.0 / _norm(q))[..., None]
    cases = [  # (which component is largest, 4 x its square, the others as (index, 4 x it x the largest))
        (0, 1 + trace, ((1, m7 - m5), (2, m2 - m6), (3, m3 - m1))),
        (1, 1 + m0 - m4 - m8, ((0, m7 - m5), (2, m1 + m3), (3, m2 + m6))),
        (2, 1 - m0 + m4 - m8, ((0, m2 - m6), (1, m1 + m3), (3, m5 + m7))),
        (3, 1 - m0 - m4 + m8, ((0, m3 - m1), (1, m2 + m6), (2, m5 + m7))),
    ]
    pick = np.where(trace > 0, 0, np.where((m0 > m4) & (m0 > m8), 1, np.where(m4 > m8, 2, 3)))
    q = np.zeros(m.shape[:-1] + (4,))
    for case, (i, s, rest) in enumerate(cases):
        sel = pick == case
        if sel.any():
            big = 0.5 * np.sqrt(s[sel])
            q[sel, i] = big
            for j, num in rest:
                q[sel, j] = 0.25 * num[sel] / big
    return q * (1.0 / _norm(q))[..., None]


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (..., 3) of quaternions (..., 4), as :func:`dostwins.geometry.quat_to_euler`
    (gimbal lock: all of it in yaw)."""
    m = quat_to_mat(q)
    pitch = np.arcsin(np.minimum(1.0, np.maximum(-1.0, -m[..., 6])))  # np.clip's wrapper costs more than this
    free = np.abs(m[..., 6]) < 1 - 1e-9
    turns = np.arctan2(m[..., [7, 3, 1]] * [1.0, 1.0, -1.0], m[..., [8, 0, 4]])  # roll, yaw, yaw at gimbal lock
    return np.stack([np.where(free, turns[..., 0], 0.0), pitch, np.where(free, turns[..., 1], turns[..., 2])], -1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (angle in [0, pi]) of unit quaternions (..., 4), as
    :func:`dostwins.geometry.quat_to_rotvec` (MuJoCo's ``mju_quat2Vel`` of the quaternion with w >= 0)."""
    q = np.where((q[..., :1] >= 0), q, -q)
    v = q[..., 1:]
    s = _norm(v)
    axis = np.where((s < MIN_NORM)[..., None], [1.0, 0.0, 0.0], v * (1.0 / np.where(s < MIN_NORM, 1.0, s))[..., None])
    speed = 2 * np.arctan2(s, q[..., 0])
    speed = np.where(speed > math.pi, speed - 2 * math.pi, speed)
    return axis * speed[..., None]


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3), as :func:`dostwins.geometry.rotvec_to_quat`."""
    angle = _norm(v)
    none = angle < 1e-12
    axis = v / np.where(none, 1.0, angle)[..., None]
    half = 0.5 * angle
    q = np.concatenate([np.cos(half)[..., None], axis * np.sin(half)[..., None]], axis=-1)
    return np.where(none[..., None], [1.0, 0.0, 0.0, 0.0], q)
