"""Excitation trajectories: what a lab plays on its robot, logging commanded and measured joints, to calibrate the
twin's drive (``dostwins excite``).

Each excited arm joint follows a multisine around the home pose: harmonics of one base frequency (the active
part of the trajectory is one period), every joint on its own interleaved set of harmonics (so the joints'
motions are uncorrelated), from ``min_frequency`` to ``max_frequency``, with seeded random phases and
amplitudes falling as 1/sqrt(f). Each joint's sum is scaled to stay within ``amplitude`` of home and within
its joint limits (less ``limit_margin``), under ``max_velocity`` and ``max_acceleration``; a cosine ramp of
``ramp_s`` at both ends starts and ends at rest at home. Grippers open and close every ``gripper_period_s``
(smooth 0.3 s transitions). The commanded path is then checked in the twin of the cell: sampled every 10 ms,
no robot geom may come within ``clearance`` of anything it does not touch at home (the scene's table and
objects), nor within a third of it of the robot's other links, and the tool centre point stays ``tcp_height``
above the table. Where it does not, every amplitude shrinks by 20% and the check runs again.

Outputs (``write_trajectory``):

- ``traj.csv``: ``t,q_cmd.<joint>...,q_cmd.gripper`` (seconds; rad; gripper command 0 closed .. 1 open), one row
  per tick at ``rate`` Hz; joint names as in the robot model.
- ``traj.json`` (same stem): ``{"format": "dostwins-excitation", "version": 1, "robot", "controller": "joint",
  "fps", "action_names", "action_meaning": "absolute", "actions": [[...], ...], "home", "seed", "limits",
  "amplitude_scale"}``: each row of ``actions`` is the Dexdata ``action`` of the ``joint`` controller (names as
  ``dostwins collect --controller joint`` writes them in meta.json), row i at time i / fps.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from dexvla.data.fsio import write_atomic

from ..robots.spec import ROBOT_PREFIX, RobotSpec
from ..scene.build import Scene
from .logs import CMD, LogError, check_times, controller_layout, controller_names, joint_columns, name_table


@dataclass(frozen=True)
class ExciteConfig:
    seconds: float = 60.0  # length of the trajectory, ramps included
    rate: float = 500.0  # Hz: rows of the trajectory (the controller's tick)
    seed: int = 0  # phases of the multisines
    amplitude: float = 0.4  # rad: the largest excursion of a joint from home
    max_velocity: float = 1.0  # rad/s, every joint
    max_acceleration: float = 8.0  # rad/s^2, every joint
    min_frequency: float = 0.05  # Hz: the lowest harmonic used
    max_frequency: float = 2.0  # Hz: the highest harmonic used
    ramp_s: float = 2.0  # s: cosine ramps from and back to rest at home (at most a sixth of the trajectory)
    gripper_period_s: float = 4.0  # s: one open-close cycle of the grippers (0: grippers stay open)
    limit_margin: float = 0.1  # rad: kept from every joint limit
    clearance: float = 0.03  # m: kept between a robot geom and anything it does not touch at home
    tcp_height: float = 0.08  # m: the tool centre point stays this far above the table
    joints: tuple[str, ...] | None = None  # the joints to excite (names as in logs); None: every arm joint

    def __post_init__(self) -> None:
        for name in ("seconds", "rate", "amplitude", "max_velocity", "max_acceleration", "max_frequency"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"excite: {name} must be a number > 0, got {v!r}")
        for name in ("ramp_s", "gripper_period_s", "limit_margin", "clearance", "tcp_height", "min_frequency"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"excite: {name} must be a number >= 0, got {v!r}")
        if self.seconds * self.rate < 10:
            raise ValueError(f"excite: {self.seconds} s at {self.rate} Hz is under 10 rows")


@dataclass
class Trajectory:
    """Commanded joint targets over time: columns are the arm joints then the grippers (0 closed .. 1 open)."""

    t: np.ndarray  # float64[T]
    q_cmd: np.ndarray  # float64[T, J]
    names: list[str]
    n_arm: int
    info: dict = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return 1.0 / float(np.median(np.diff(self.t)))


# ---------------------------------------------------------------------------------------------- design
def joint_limits(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Each arm joint's (low, high) command range: its joint range within its actuator's control range."""
    m, b = scene.model, scene.binding
    lo, hi = [], []
    for a in b.arms:
        for qadr, aid in zip(a.qpos, a.actuators, strict=True):
            jid = int(np.flatnonzero(m.jnt_qposadr == qadr)[0])
            r_lo, r_hi = (m.jnt_range[jid] if m.jnt_limited[jid] else (-math.inf, math.inf))
            if m.actuator_ctrllimited[aid]:
                r_lo, r_hi = max(r_lo, m.actuator_ctrlrange[aid, 0]), min(r_hi, m.actuator_ctrlrange[aid, 1])
            lo.append(r_lo)
            hi.append(r_hi)
    return np.asarray(lo), np.asarray(hi)


def _window(t: np.ndarray, ramp: float) -> np.ndarray:
    if ramp <= 0:
        return np.ones_like(t)
    end = t[-1]
    up = np.clip(t / ramp, 0, 1)
    down = np.clip((end - t) / ramp, 0, 1)
    return (0.5 - 0.5 * np.cos(np.pi * up)) * (0.5 - 0.5 * np.cos(np.pi * down))


def _multisines(cfg: ExciteConfig, t: np.ndarray, n: int, ramp: float, rng: np.random.Generator) -> np.ndarray:
    """[T, n] unit-free multisines on interleaved harmonics, windowed."""
    period = max(t[-1] - 2 * ramp, 1.0)
    f0 = 1.0 / period
    w = _window(t, ramp)
    out = np.zeros((len(t), n))
    for i in range(n):
        ks = np.arange(i + 1, int(cfg.max_frequency / f0) + 1, n)
        ks = ks[ks * f0 >= cfg.min_frequency] if np.any(ks * f0 >= cfg.min_frequency) else ks[-1:]
        if not len(ks):
            ks = np.array([i + 1])
        f = ks * f0
        phases = rng.uniform(0, 2 * np.pi, len(ks))
        amp = 1.0 / np.sqrt(f)
        out[:, i] = w * (np.sin(2 * np.pi * f[None, :] * (t[:, None] - ramp) + phases[None, :]) * amp).sum(axis=1)
    return out


def _scale_to_limits(x: np.ndarray, dt: float, amp: np.ndarray, vmax: float, amax: float) -> np.ndarray:
    v = np.gradient(x, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    with np.errstate(divide="ignore"):
        s = np.minimum.reduce([amp / np.abs(x).max(axis=0), vmax / np.abs(v).max(axis=0),
                               amax / np.abs(a).max(axis=0)])
    return x * np.where(np.isfinite(s), s, 0.0)


def _gripper(cfg: ExciteConfig, t: np.ndarray, ramp: float, n_arms: int) -> np.ndarray:
    g = np.ones((len(t), n_arms))
    if cfg.gripper_period_s <= 0:
        return g
    tau = 0.3
    active = (t >= ramp) & (t <= t[-1] - ramp)
    for k in range(n_arms):
        phase = ((t - ramp) / cfg.gripper_period_s + 0.5 * k / n_arms) % 1.0
        half = cfg.gripper_period_s / 2
        u = phase * cfg.gripper_period_s  # seconds into the cycle: open for the first half, closed after
        closing = np.clip((u - half) / tau, 0, 1)
        opening = np.clip(u / tau, 0, 1)
        shape = np.where(u < half, 0.5 - 0.5 * np.cos(np.pi * opening), 0.5 + 0.5 * np.cos(np.pi * closing))
        # the first half-cycle starts open (no opening ramp from a closed state that never was)
        shape = np.where((t - ramp) < half, 1.0, shape)
        g[:, k] = np.where(active, shape, 1.0)
    return g


def design(cfg: ExciteConfig, scene: Scene, scale: float = 1.0) -> Trajectory:
    """The trajectory for ``cfg`` with every joint amplitude times ``scale`` (no collision check)."""
    b = scene.binding
    joints, grippers = joint_columns(scene.robot)
    table = name_table(scene.robot)
    excited = joints if cfg.joints is None else []
    for j in cfg.joints or ():
        if j not in table or table[j] not in joints:
            raise ValueError(f"excite: no arm joint {j!r} on {scene.robot.name} (joints: {', '.join(joints)})")
        excited.append(table[j])
    idx = [joints.index(j) for j in dict.fromkeys(excited)]
    n_rows = int(round(cfg.seconds * cfg.rate)) + 1
    dt = 1.0 / cfg.rate
    t = np.arange(n_rows) * dt
    ramp = min(cfg.ramp_s, cfg.seconds / 6)
    rng = np.random.default_rng(cfg.seed)
    home = b.home.copy()
    lo, hi = joint_limits(scene)
    room = np.minimum(hi - cfg.limit_margin - home, home - cfg.limit_margin - lo)
    amp = np.clip(np.minimum(cfg.amplitude, room), 0.0, None) * scale
    x = _multisines(cfg, t, len(idx), ramp, rng)
    x = _scale_to_limits(x, dt, amp[idx], cfg.max_velocity, cfg.max_acceleration)
    q = np.tile(home, (n_rows, 1))
    q[:, idx] += x
    g = _gripper(cfg, t, ramp, len(b.arms))
    info = {"robot": scene.robot.name, "scene": scene.spec.name, "seed": cfg.seed, "amplitude_scale": scale,
            "excited": [joints[i] for i in idx], "home": home.tolist(), "config": asdict(cfg)}
    return Trajectory(t, np.concatenate([q, g], axis=1), joints + grippers, len(joints), info)


# ---------------------------------------------------------------------------------------------- checks
def robot_geoms(m: mujoco.MjModel) -> np.ndarray:
    """Per geom: a colliding geom of the robot."""
    body_robot = np.array([m.body(i).name.startswith(ROBOT_PREFIX) for i in range(m.nbody)])
    collide = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
    return body_robot[m.geom_bodyid] & collide


def set_pose(scene: Scene, d: mujoco.MjData, row: np.ndarray, n_arm: int) -> None:
    """Put ``row`` (the arm joints, then at ``n_arm + k`` arm k's gripper, 0 closed .. 1 open) in ``d.qpos``."""
    b = scene.binding
    i = 0
    for k, a in enumerate(b.arms):
        d.qpos[a.qpos] = row[i: i + a.n]
        d.qpos[a.finger_qpos] = a.finger_closed + np.clip(row[n_arm + k], 0, 1) * (a.finger_open - a.finger_closed)
        i += a.n


def robot_contacts(m: mujoco.MjModel, d: mujoco.MjData, robot: np.ndarray) -> set[tuple[int, int]]:
    """The (lower, higher) geom pairs in contact at ``d.qpos`` with a robot geom (``robot``: robot_geoms) in them."""
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    out = set()
    for c in d.contact[: d.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if robot[g1] or robot[g2]:
            out.add((min(g1, g2), max(g1, g2)))
    return out


def contacts_at_home(scene: Scene, m: mujoco.MjModel, d: mujoco.MjData, robot: np.ndarray) -> set[tuple[int, int]]:
    """The robot's contacts at home with the grippers open or closed (fingers near each other, links that touch by
    design): what a path may keep touching. Leaves ``d`` at home, grippers open."""
    b = scene.binding
    allowed: set[tuple[int, int]] = set()
    for g in (0.0, 1.0):
        set_pose(scene, d, np.r_[b.home, np.full(len(b.arms), g)], len(b.home))
        allowed |= robot_contacts(m, d, robot)
    return allowed


def check_trajectory(traj: Trajectory, scene: Scene, clearance: float, tcp_height: float,
                     every_s: float = 0.01) -> str | None:
    """Why the commanded path is unsafe in this cell (the first problem), or None."""
    m = copy.copy(scene.model)  # the clearance goes into a copy's geom margins
    robot = robot_geoms(m)
    # a contact's margin is the larger of its geoms': robot-world pairs get ``clearance``, robot-robot pairs
    # (links of one arm, a hand near its wrist) a third of it
    m.geom_margin[robot] = clearance / 3
    m.geom_margin[~robot] = clearance
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    scene_d = scene.nominal_data()
    d.qpos[:] = scene_d.qpos
    allowed = contacts_at_home(scene, m, d, robot)
    floor = scene.spec.table.height + tcp_height
    step = max(1, int(round(every_s * traj.rate)))
    for r in range(0, len(traj.t), step):
        set_pose(scene, d, traj.q_cmd[r], traj.n_arm)
        for pair in robot_contacts(m, d, robot) - allowed:
            names = [m.geom(g).name or m.body(m.geom_bodyid[g]).name for g in pair]
            return f"at t={traj.t[r]:.2f} s {names[0]} comes within {clearance} m of {names[1]}"
        for k, a in enumerate(scene.binding.arms):
            z = d.site_xpos[a.site][2]
            if z < floor:
                return (f"at t={traj.t[r]:.2f} s the tool centre point of arm {a.spec.name!r} is "
                        f"{z - floor + tcp_height:.3f} m above the table (the floor is {tcp_height} m)")
    return None


def excitation(cfg: ExciteConfig, scene: Scene, tries: int = 10) -> Trajectory:
    """A safe excitation trajectory in ``scene`` (its amplitudes shrunk by 20% per failed check)."""
    scale = 1.0
    for _ in range(tries):
        traj = design(cfg, scene, scale)
        problem = check_trajectory(traj, scene, cfg.clearance, cfg.tcp_height)
        if problem is None:
            traj.info["limits"] = {"amplitude": cfg.amplitude * scale, "max_velocity": cfg.max_velocity,
                                   "max_acceleration": cfg.max_acceleration, "clearance": cfg.clearance,
                                   "tcp_height": cfg.tcp_height, "limit_margin": cfg.limit_margin}
            return traj
        scale *= 0.8
    raise ValueError(f"excite: no safe trajectory in {scene.spec.source}: even at {scale / 0.8:.0%} of the "
                     f"amplitude, {problem}; lower --amplitude or --clearance, or clear the scene")


# ---------------------------------------------------------------------------------------------- files
def write_trajectory(traj: Trajectory, path: str | Path, robot: RobotSpec) -> tuple[Path, Path]:
    """``path`` (.csv) and the Dexdata-compatible JSON beside it (same stem, .json; its actions in the ``joint``
    controller's layout: arm by arm, the joints then the gripper)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["t"] + [f"{CMD}.{n}" for n in traj.names]
    rows = np.concatenate([traj.t[:, None], traj.q_cmd], axis=1)
    lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row) for row in rows]
    write_atomic(path, "\n".join(lines) + "\n")
    js = path.with_suffix(".json")
    layout = controller_layout(robot)
    order = [traj.names.index(n) if n in traj.names else -1 for n in layout]
    rows = np.concatenate([traj.q_cmd, np.ones((len(traj.t), 1))], axis=1)[:, order]  # no gripper column: open
    doc = {"format": "dostwins-excitation", "version": 1, "robot": robot.name, "controller": "joint",
           "fps": float(f"{traj.rate:.9g}"), "action_names": controller_names(robot), "action_meaning": "absolute",
           **{k: v for k, v in traj.info.items() if k not in ("robot",)},
           "actions": [[float(f"{v:.9g}") for v in row] for row in rows]}
    write_atomic(js, json.dumps(doc, separators=(",", ":")) + "\n")
    return path, js


def read_trajectory(path: str | Path, robot_names: tuple[list[str], list[str]], table: dict[str, str]) -> Trajectory:
    """A trajectory CSV (``t,q_cmd.<joint>...``; other columns, such as ``q_meas.*``, are ignored)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such trajectory")
    joints, grippers = robot_names
    raw = np.genfromtxt(path, delimiter=",", names=True, deletechars="", dtype=np.float64)
    cols = raw.dtype.names or ()
    if "t" not in cols:
        raise LogError(f"{path}: missing column 't'")
    found = {}
    for c in cols:
        kind, _, name = c.partition(".")
        if kind == CMD:
            if name not in table:
                raise LogError(f"{path}: column {c}: no joint {name!r} (joints: {', '.join(joints)})")
            found[table[name]] = c
    for j in joints:
        if j not in found:
            raise LogError(f"{path}: missing column {CMD}.{j}")
    names = joints + [g for g in grippers if g in found]
    t = np.atleast_1d(raw["t"]).astype(np.float64)
    check_times(t, str(path))
    q = np.stack([np.atleast_1d(raw[found[n]]) for n in names], axis=1)
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        raise LogError(f"{path}: row {bad[0][0] + 1}: column {found[names[bad[0][1]]]}: not a finite number")
    return Trajectory(t, q, names, len(joints), {"source": str(path)})
