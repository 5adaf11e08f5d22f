"""Replaying one recorded episode in its twin: the loop, and what it measures at every step.

The twin is reset with the episode's seed (the layout's model-side changes: colours, lights, moved fixtures), then
put at the first recorded state: the line's ``sim`` key when there is one (MuJoCo's integration state, the
controller's, drive's and task's: :meth:`~dostwins.env.TwinEnv.set_sim_state`), else the recorded joint positions
and gripper openings (the robot at rest there; objects where the seed put them). Then, per recorded step ``t``:

- ``actions`` mode: the twin's state after ``t`` of the recorded actions (open loop, through the recording's
  controller; actions are fed as the float32 values stored, which is what the recorder passed), compared with
  recorded state ``t``; after the last action, the task's success;
- ``states`` mode: the twin put at recorded state ``t`` (so motion errors measure only how well a state is
  restored; frames measure appearance alone).

Each step the twin's cameras render and are compared with the recorded frames (PSNR, SSIM; recorded frames are
undistorted first where the camera's calibration has ``distortion``), and the step goes to the optional sinks
(``replay.mp4``, a rerun recording). :func:`run` returns what was measured (:mod:`dostwins.replay.report` writes it).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import mujoco
import numpy as np

from dexvla.progress import Progress

from ..geometry import euler_to_quat, quat_mul
from ..robots.spec import ROBOT_PREFIX
from . import metrics
from .episode import RecordedEpisode
from .options import ReplayOptions
from .setup import Twin
from .undistort import undistorters

if TYPE_CHECKING:
    from ..env import TwinEnv


@dataclass
class Motion:
    """A trajectory as replay compares it, per step: arm joints [N, J] (None: not known), tool poses in the robot's
    base frame [N, A, 3] metres and [N, A, 4] wxyz, gripper openings [N, A], object poses {name: [N, 7]} (world)."""

    joints: np.ndarray | None
    ee_pos: np.ndarray
    ee_quat: np.ndarray
    gripper: np.ndarray
    objects: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def zeros(cls, steps: int, joints: int, arms: int, objects: list[str]) -> Motion:
        return cls(np.zeros((steps, joints)), np.zeros((steps, arms, 3)), np.zeros((steps, arms, 4)),
                   np.zeros((steps, arms)), {n: np.zeros((steps, 7)) for n in objects})


class Sink(Protocol):
    """What receives each replayed step (``replay.mp4``, a rerun recording)."""

    def step(self, t: int, recorded: dict[str, np.ndarray], twin: dict[str, np.ndarray]) -> None: ...

    def close(self) -> None: ...


# ---------------------------------------------------------------------------------------------- the recording
def recorded_motion(rec: RecordedEpisode, twin: Twin) -> Motion:
    """What the recording says the robot (and objects) did, in the twin's joint order and frames."""
    env = twin.env
    b = env.scene.binding
    arms = len(b.arms)
    n = rec.steps
    qadr = np.concatenate([a.qpos for a in b.arms])
    gripper = rec.state[:, twin.gripper_dims].astype(np.float64)
    if rec.has_sim:
        sims = [s for s in rec.sim if s is not None]
        joints = np.asarray([s["qpos"] for s in sims], dtype=np.float64)[:, qadr]
        ee = np.asarray([s["ee"] for s in sims], dtype=np.float64).reshape(n, arms, 7)
        names = list((sims[0].get("objects") or {}))
        objects = {o: np.asarray([s["objects"][o] for s in sims], dtype=np.float64) for o in names}
        return Motion(joints, ee[..., :3], ee[..., 3:], gripper, objects)
    if twin.joint_dims is not None:
        joints = rec.state[:, twin.joint_dims].astype(np.float64)
        pos, quat = np.zeros((n, arms, 3)), np.zeros((n, arms, 4))
        for t in range(n):
            for a, (p, q) in enumerate(env.ik.forward(joints[t])):
                pos[t, a], quat[t, a] = p, q
        return Motion(joints, pos, quat, gripper)
    assert twin.ee_dims is not None  # build_twin refused a recording with neither
    pose = rec.state[:, twin.ee_dims].astype(np.float64)  # [N, A, 6]: xyz, roll pitch yaw from the home tool frame
    quat = np.asarray([[quat_mul(env.controller.ref_quats[a], euler_to_quat(pose[t, a, 3:])) for a in range(arms)]
                       for t in range(n)]).reshape(n, arms, 4)
    return Motion(None, pose[..., :3], quat, gripper)


# ---------------------------------------------------------------------------------------------- putting the twin
def _robot_dofs(model: mujoco.MjModel) -> np.ndarray:
    return np.asarray([model.jnt_dofadr[j] + k for j in range(model.njnt)
                       if model.joint(j).name.startswith(ROBOT_PREFIX)
                       for k in range({0: 6, 1: 3}.get(int(model.jnt_type[j]), 1))], dtype=np.int64)


def put_robot(env: TwinEnv, q: np.ndarray, grips: np.ndarray, dofs: np.ndarray | None = None) -> None:
    """The robot at rest at arm joints ``q`` with gripper openings ``grips`` (0 closed .. 1 open), its actuators
    holding that pose; the rest of the scene as it is. ``dofs``: the robot's DoFs (:func:`_robot_dofs` of the
    model, found when not given)."""
    b, d = env.scene.binding, env.data
    k = 0
    for a, g in zip(b.arms, np.clip(grips, 0.0, 1.0), strict=True):
        d.qpos[a.qpos] = q[k: k + a.n]
        d.qpos[a.finger_qpos] = a.finger_closed + g * (a.finger_open - a.finger_closed)
        k += a.n
    d.qvel[_robot_dofs(env.model) if dofs is None else dofs] = 0.0
    d.ctrl[b.arm_actuators] = q
    d.ctrl[b.grip_actuators] = b.gripper_ctrl(np.asarray(grips, dtype=np.float64))
    mujoco.mj_forward(env.model, d)


class Placer:
    """Puts the twin at recorded state ``t``: the ``sim`` key, else joints (recorded, or solved from recorded
    tool poses by IK, warm-started at the previous step's solution)."""

    def __init__(self, rec: RecordedEpisode, twin: Twin, motion: Motion):
        self.rec, self.twin, self.motion = rec, twin, motion
        self._q: np.ndarray | None = None
        self._dofs = _robot_dofs(twin.env.model)  # once: a walk over every joint's name

    def joints(self, t: int) -> np.ndarray:
        if self.motion.joints is not None:
            return self.motion.joints[t]
        env = self.twin.env
        start = self._q if self._q is not None else env.scene.binding.home
        targets = [(self.motion.ee_pos[t, a], self.motion.ee_quat[t, a]) for a in range(self.motion.ee_pos.shape[1])]
        self._q = env.ik.solve(start, targets, iterations=200 if self._q is None else 50)
        return self._q

    def put(self, t: int) -> None:
        env = self.twin.env
        sim = self.rec.sim[t]
        if sim is not None:
            env.set_sim_state(sim)
            return
        put_robot(env, self.joints(t), self.motion.gripper[t], self._dofs)
        if t == 0:
            env.drive.reset()
            env.data.time = 0.0
            env.steps = 0


def _measure(env: TwinEnv, motion: Motion, t: int) -> None:
    b, d = env.scene.binding, env.data
    if motion.joints is not None:
        motion.joints[t] = b.joint_positions(d)
    for a in range(len(b.arms)):
        motion.ee_pos[t, a], motion.ee_quat[t, a] = b.ee_pose(d, a)
        motion.gripper[t, a] = np.float32(b.gripper_opening(d, a))  # as states record it
    for name, arr in motion.objects.items():
        p, q = env.scene.object_pose(d, name)
        arr[t, :3], arr[t, 3:] = p, q


# ---------------------------------------------------------------------------------------------- frames
class _Frames:
    """Per camera: PSNR and SSIM per frame against the recording, the format floor, and the worst frames."""

    def __init__(self, cameras: list[str], keep: int, pix_fmt: dict[str, str]):
        self.psnr: dict[str, list[float]] = {c: [] for c in cameras}
        self.ssim: dict[str, list[float]] = {c: [] for c in cameras}
        self.floor: dict[str, list[float]] = {c: [] for c in cameras}
        self.pix_fmt = pix_fmt
        self.keep = keep
        self.worst: dict[str, list[tuple[float, int, np.ndarray, np.ndarray]]] = {c: [] for c in cameras}

    def add(self, t: int, cam: str, recorded: np.ndarray, twin: np.ndarray) -> None:
        p = metrics.psnr(recorded, twin)
        self.psnr[cam].append(p)
        self.ssim[cam].append(metrics.ssim(recorded, twin))
        self.floor[cam].append(metrics.psnr(twin, _through_format(twin, self.pix_fmt[cam])))
        if self.keep:
            heap = self.worst[cam]  # a min-heap of -psnr: the kept frame with the highest PSNR is popped first
            item = (-p, t, recorded, twin)
            if len(heap) < self.keep:
                heapq.heappush(heap, item)
            elif -p > heap[0][0]:
                heapq.heapreplace(heap, item)

    def ranked(self, cam: str) -> list[tuple[float, int, np.ndarray, np.ndarray]]:
        """The kept worst frames of ``cam``, worst first (lowest PSNR; ties by step): (-psnr, step, recorded,
        twin)."""
        return sorted(self.worst[cam], key=lambda w: (-w[0], w[1]))


def _through_format(img: np.ndarray, pix_fmt: str) -> np.ndarray:
    """``img`` converted to the recorded video's pixel format and back (4:2:0 chroma for yuv420p): the loss a
    perfect twin frame suffers before any coding."""
    import av

    if pix_fmt in ("", "rgb24", "gbrp"):
        return img
    f = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
    return f.reformat(format=pix_fmt, threads=1).reformat(format="rgb24", threads=1).to_ndarray()


# ---------------------------------------------------------------------------------------------- the loop
@dataclass
class Replayed:
    """What one replay produced (before it is summarized into the report)."""

    rec: RecordedEpisode
    twin: Twin
    recorded: Motion
    replayed: Motion
    frames: _Frames | None
    sim: dict[str, Any] | None
    success: dict[str, Any]
    timing: dict[str, float]


def _sim_diff(now: dict[str, Any], want: dict[str, Any]) -> tuple[bool, float]:
    """Whether the twin's sim state equals the recorded one bit for bit (integration state, joint positions, tool
    and object poses), and the largest absolute difference of ``qpos`` (every joint of the scene)."""
    exact = all(now.get(k) == want.get(k) for k in ("state", "qpos", "ee", "objects"))
    diff = float(np.max(np.abs(np.asarray(now["qpos"]) - np.asarray(want["qpos"])))) if not exact else 0.0
    return exact, diff


def run(rec: RecordedEpisode, twin: Twin, opts: ReplayOptions, sinks: list[Sink] | None = None,
        progress: bool = False) -> Replayed:
    """Replay ``rec`` in ``twin`` (see the module docstring); each step goes to ``sinks``."""
    env = twin.env
    sinks = sinks or []
    recorded = recorded_motion(rec, twin)
    n = rec.steps
    b = env.scene.binding
    replayed = Motion.zeros(n, sum(a.n for a in b.arms), len(b.arms), list(recorded.objects))
    if recorded.joints is None:
        replayed.joints = None
    cameras = [c.name for c in rec.meta.cameras] if opts.render else []
    frames = _Frames(cameras, opts.worst_frames, twin.pix_fmts) if cameras else None
    streams = {c: rec.frames(c) for c in cameras}
    undistort = undistorters(env, cameras)  # a calibrated lens distortion removed from the recorded frames
    sim_exact, sim_first, sim_diff, targets_exact = 0, None, 0.0, None
    success_at: int | None = None
    timing = {"step_s": 0.0, "render_s": 0.0, "compare_s": 0.0, "sinks_s": 0.0}
    placer = Placer(rec, twin, recorded)
    t_start = time.perf_counter()
    env.reset(twin.seed or 0)
    placer.put(0)
    obs = env.observation()
    with Progress(f"replay {rec.name}", n, unit="steps", enabled=progress) as bar:
        for t in range(n):
            if t > 0 and opts.mode == "states":
                t0 = time.perf_counter()
                placer.put(t)
                obs = env.observation()
                timing["render_s"] += time.perf_counter() - t0
            _measure(env, replayed, t)
            want = rec.sim[t]
            if want is not None:
                exact, diff = _sim_diff(env.sim_state(), want)
                sim_exact += exact
                sim_diff = max(sim_diff, diff)
                if not exact and sim_first is None:
                    sim_first = t
            if twin.task is not None and opts.mode == "states" and success_at is None and env.task.success(env):
                success_at = t
            t0 = time.perf_counter()
            rec_imgs = {c: undistort[c](next(streams[c])) for c in cameras}
            twin_imgs = {c: obs["images"][c] for c in cameras}
            for c in cameras:
                frames.add(t, c, rec_imgs[c], twin_imgs[c])
            t1 = time.perf_counter()
            for s in sinks:
                s.step(t, rec_imgs, twin_imgs)
            timing["compare_s"] += t1 - t0
            timing["sinks_s"] += time.perf_counter() - t1
            if opts.mode == "actions" or t == n - 1:  # states mode: the last action too, for the task's success
                t0 = time.perf_counter()
                obs, _r, _done, _trunc, info = env.step(rec.executed[t][twin.action_order])
                timing["step_s"] += time.perf_counter() - t0
                if want is not None and "target" in want:
                    same = np.concatenate(env.last_targets).tolist() == want["target"]
                    targets_exact = same if targets_exact is None else targets_exact and same
                if twin.task is not None and success_at is None and info["success"]:
                    success_at = t + 1  # after this many actions
            bar.update(1)
    timing["wall_s"] = time.perf_counter() - t_start
    sim = None
    if rec.has_sim:
        sim = {"compared": n, "exact": sim_exact, "bit_exact": sim_exact == n, "first_mismatch": sim_first,
               "max_qpos_diff": sim_diff, "targets_exact": targets_exact}
    success = {"recorded": _recorded_success(rec), "replay": None if twin.task is None else success_at is not None,
               "replay_step": success_at}
    return Replayed(rec, twin, recorded, replayed, frames, sim, success, timing)


def _recorded_success(rec: RecordedEpisode) -> bool | None:
    """The recording's own verdict: the episode record's ``success``; a ``dostwins collect`` dataset holds only
    episodes its expert finished (True); otherwise unknown (None)."""
    s = rec.record.get("success")
    if isinstance(s, bool):
        return s
    if rec.meta.extra.get("generator") == "dostwins collect":
        return True
    return None


def realtime_factor(steps: int, fps: float, seconds: float) -> float:
    """How many times faster than the recording ran (its duration over the replay's)."""
    return (steps / fps) / seconds if seconds > 0 else math.inf
