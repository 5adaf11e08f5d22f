"""Scripted experts: motion through end-effector waypoints (solved by the controller's IK) and grasp logic.

An expert is a queue of segments; each moves every arm's tool from where it is to a target pose at a
bounded speed (straight lines, slerped orientations) with a gripper command, or holds still for a few
steps. Plans may depend on where objects are when a segment starts (``lazy`` segments), which closes
the loop on grasps that shifted an object. ``act(env)`` returns the action for the env's controller.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..geometry import axis_angle_quat, quat_distance, quat_mul, quat_to_mat, wrap_angle

if TYPE_CHECKING:
    from ..env import TwinEnv

Pose = tuple[np.ndarray, np.ndarray]  # (xyz, wxyz) in the robot's base frame


@dataclass
class Segment:
    targets: list[Pose | None] | Callable[[TwinEnv], list[Pose | None]]  # None: that arm stays where it is
    grips: list[float]
    speed: float = 0.25  # m/s of the tool
    turn_speed: float = 1.5  # rad/s
    min_steps: int = 1
    hold: int = 0  # extra steps at the target (e.g. to let a grasp settle)


@dataclass
class SegmentPlan:
    """A segment as planned when it starts: per arm the tool's start and goal poses (base frame), the steps of
    the eased path between them (``steps``; step k of 1..steps is at ``smoothstep(k / steps)``), then ``hold``
    steps at the goal, with the gripper commands ``grips``."""

    starts: list[Pose]
    goals: list[Pose]
    steps: int
    hold: int
    grips: list[float]


class Expert:
    def __init__(self, env: TwinEnv):
        self.env = env
        self.segments: deque[Segment] = deque()
        self._path: list[list[Pose]] | None = None
        self._grips: list[float] = [1.0] * len(env.scene.binding.arms)
        self._hold: list[Pose] | None = None
        self._i = 0

    # ---- building plans
    def move(self, targets: list[Pose | None] | Callable[[TwinEnv], list[Pose | None]],
             grips: list[float] | None = None, **kw) -> Expert:
        self.segments.append(Segment(targets, list(grips) if grips is not None else list(self._last_grips()), **kw))
        return self

    def grip(self, grips: list[float], steps: int = 6) -> Expert:
        """Open/close grippers in place, then wait ``steps`` for the fingers to settle."""
        self.segments.append(Segment([None] * len(grips), list(grips), min_steps=1, hold=steps))
        return self

    def _last_grips(self) -> list[float]:
        return self.segments[-1].grips if self.segments else self._grips

    def with_grip(self, arm: int, value: float) -> list[float]:
        """The gripper commands of the last planned segment with ``arm``'s set to ``value``."""
        g = list(self._last_grips())
        g[arm] = value
        return g

    @property
    def done(self) -> bool:
        return not self.segments and self._path is None

    # ---- running
    def next_plan(self) -> SegmentPlan | None:
        """The next segment planned from where the tools are now (its targets computed from the env's state),
        taken off the queue; None when the queue is empty. :meth:`act` and a batch's experts
        (:mod:`dostwins.tasks.batched_expert`) both step through the segments this way."""
        if not self.segments:
            return None
        seg = self.segments.popleft()
        env = self.env
        targets = seg.targets(env) if callable(seg.targets) else seg.targets
        starts = [env.scene.binding.ee_pose(env.data, i) for i in range(len(targets))]
        goals = [t if t is not None else s for t, s in zip(targets, starts, strict=True)]
        dt = 1.0 / env.task.control_hz
        n = seg.min_steps
        for (sp, sq), (gp, gq) in zip(starts, goals, strict=True):
            n = max(n, math.ceil(np.linalg.norm(gp - sp) / (seg.speed * dt)),
                    math.ceil(quat_distance(sq, gq) / (seg.turn_speed * dt)))
        n += n // 3  # room for easing in and out (smoothstep: no velocity jump at either end)
        return SegmentPlan(starts, goals, n, seg.hold, seg.grips)

    def _plan(self, plan: SegmentPlan) -> None:
        path = []
        for k in range(1, plan.steps + 1):
            u = smoothstep(k / plan.steps)
            path.append([(sp + (gp - sp) * u, _slerp(sq, gq, u)) for (sp, sq), (gp, gq) in zip(plan.starts, plan.goals,
                                                                                                 strict=True)])
        path += [path[-1]] * plan.hold
        self._path, self._i, self._grips = path, 0, plan.grips

    def act(self, env: TwinEnv) -> np.ndarray:
        if self._path is None or self._i >= len(self._path):
            self._path = None
            plan = self.next_plan()
            if plan is not None:
                self._plan(plan)
        if self._path is None:  # plan finished: hold the last target (or where the tool is, if none)
            targets = self._hold or [env.scene.binding.ee_pose(env.data, i) for i in range(len(self._grips))]
        else:
            targets = self._path[self._i]
            self._i += 1
            if self._i >= len(self._path) and not self.segments:
                self._path = None
        self._hold = targets
        return env.controller.action_for(env.data, targets, self._grips)


def smoothstep(u: float | np.ndarray) -> float | np.ndarray:
    """The eased fraction of a path at ``u`` in [0, 1] (zero slope at both ends)."""
    return u * u * (3.0 - 2.0 * u)


def _slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + u * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - u) * th) * a + math.sin(u * th) * b) / math.sin(th)


# ---------------------------------------------------------------------------------------------- grasp geometry
def top_down(env: TwinEnv, arm: int, yaw: float) -> np.ndarray:
    """The arm's downward tool orientation (its home orientation) turned by ``yaw`` about the vertical."""
    q_home = env.home_ee[arm][1]
    return quat_mul(axis_angle_quat([0, 0, 1], yaw), q_home)


def grasp_yaw(env: TwinEnv, arm: int, object_quat_world: np.ndarray, symmetry: float = math.pi / 2) -> float:
    """The tool yaw (relative to home) that lines the fingers up with an object, among its symmetric
    choices the one closest to the home yaw (so the wrist does not wind up)."""
    b = env.scene.binding
    R = b.base_rot.T @ quat_to_mat(object_quat_world)
    obj_yaw = math.atan2(R[1, 0], R[0, 0])
    return float(wrap_angle((obj_yaw + symmetry / 2) % symmetry - symmetry / 2))


def world_to_base(env: TwinEnv, p_world: np.ndarray) -> np.ndarray:
    return env.scene.binding.world_to_base(p_world)[0]
