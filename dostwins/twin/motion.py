"""The robot through its range in a twin: joint sweeps within the limits (what each first touches), contacts at
home, and which points of the table the tool reaches.

Contacts are MuJoCo's (``mj_collision`` at each pose, no margin) between the robot's colliding geoms and anything;
what touches at home with the grippers open or closed (a hand's fingers, links of the model that touch by design) is
allowed in the sweeps, as the excitation check does (dostwins.calib.excite). Reach is the differential IK's
(dostwins.robots.ik.RobotIK): a point counts when the solved joints put the tool centre point within ``REACH_TOL``
of it, the tool oriented as at home.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..calib.excite import contacts_at_home, joint_limits, robot_contacts, robot_geoms, set_pose
from ..scene.build import Scene

SWEEP_STEPS = 24  # poses from home to each limit
REACH_GRID = (5, 5)  # points over the table top (x, y), inset REACH_INSET from its edges
REACH_INSET = 0.05
REACH_HEIGHT = 0.05  # the tool centre point this far above the table
REACH_TOL = 0.01  # metres
REACH_ITERATIONS = 80


@dataclass
class Sweep:
    joint: str
    limits: tuple[float, float]
    free: tuple[float, float]  # the interval around home without a new contact
    hits: list[str] = field(default_factory=list)  # "at 1.25 rad: robot/hand touches table", one per side hit

    @property
    def whole(self) -> bool:
        return not self.hits


@dataclass
class Reach:
    points: np.ndarray  # (N, 3) world
    reached: np.ndarray  # (N,) bool
    error: np.ndarray  # (N,) metres
    objects: dict[str, bool]  # object name -> reachable above its nominal position
    grid: tuple[int, int] = REACH_GRID


def _name(m: mujoco.MjModel, g: int) -> str:
    return m.geom(g).name or m.body(m.geom_bodyid[g]).name or f"geom{g}"


def _owner(m: mujoco.MjModel, g: int) -> str:
    """What a geom belongs to, in words: a robot body, an object (its body), the table, the floor."""
    b = int(m.geom_bodyid[g])
    return m.body(b).name if b else _name(m, g)  # world geoms by their own name: table, floor


def home_contacts(scene: Scene) -> list[str]:
    """Contacts at home (nominal layout) between the robot's moving parts and anything not the robot, and between
    objects that overlap: each a problem."""
    m = scene.model
    d = scene.nominal_data()
    mujoco.mj_collision(m, d)
    robot = robot_geoms(m)
    moving = m.body_weldid[m.geom_bodyid] != 0
    out = []
    for c in d.contact[: d.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if robot[g1] != robot[g2] and ((robot[g1] and moving[g1]) or (robot[g2] and moving[g2])):
            out.append(f"at home {_owner(m, g1 if robot[g1] else g2)} touches {_owner(m, g2 if robot[g1] else g1)} "
                       f"({-c.dist * 1000:.1f} mm deep)")
        elif not robot[g1] and not robot[g2] and moving[g1] and moving[g2] and c.dist < -0.002 and \
                m.geom_bodyid[g1] != m.geom_bodyid[g2]:
            out.append(f"objects {_owner(m, g1)} and {_owner(m, g2)} overlap at their positions "
                       f"({-c.dist * 1000:.1f} mm)")
    return list(dict.fromkeys(out))


def sweep_joints(scene: Scene, steps: int = SWEEP_STEPS) -> list[Sweep]:
    """Each arm joint from home to each of its limits (the others at home, grippers open): the free interval and
    the first new contact on each side."""
    m = copy.copy(scene.model)
    robot = robot_geoms(m)
    d = mujoco.MjData(m)
    d.qpos[:] = scene.nominal_data().qpos
    b = scene.binding
    n_arm = len(b.home)
    grippers = len(b.arms)
    allowed = contacts_at_home(scene, m, d, robot)
    lo, hi = joint_limits(scene)
    names = [j for a in b.arms for j in a.spec.joints]
    out = []
    for j, name in enumerate(names):
        home = b.home[j]
        free = [float(lo[j]), float(hi[j])]
        hits = []
        for side, limit in ((0, lo[j]), (1, hi[j])):
            if not np.isfinite(limit):
                limit = home + (np.pi if side else -np.pi)
                free[side] = float(limit)
            prev = home
            for q in np.linspace(home, limit, steps + 1)[1:]:
                row = np.r_[b.home, np.ones(grippers)]
                row[j] = q
                set_pose(scene, d, row, n_arm)
                new = robot_contacts(m, d, robot) - allowed
                if new:
                    g1, g2 = sorted(new)[0]
                    a, o = (g1, g2) if robot[g1] else (g2, g1)
                    hits.append(f"at {q:+.2f} rad {_owner(m, a)} touches {_owner(m, o)}")
                    free[side] = float(prev)
                    break
                prev = q
        out.append(Sweep(name, (float(lo[j]), float(hi[j])), (free[0], free[1]), hits))
    return out


def table_reach(scene: Scene, grid: tuple[int, int] = REACH_GRID) -> Reach:
    """Which points of a grid over the table top, ``REACH_HEIGHT`` above it, some arm's tool reaches with the
    orientation it has at home; and the same above each object's nominal position."""
    t = scene.spec.table
    z = t.height + REACH_HEIGHT
    xs = np.linspace(-t.size[0] / 2 + REACH_INSET, t.size[0] / 2 - REACH_INSET, grid[0])
    ys = np.linspace(-t.size[1] / 2 + REACH_INSET, t.size[1] / 2 - REACH_INSET, grid[1])
    points = np.array([[x, y, z] for x in xs for y in ys])
    objs = {n: ob.spec for n, ob in scene.objects.items() if not ob.spec.fixed}
    above = np.array([[o.pos[0], o.pos[1], z] for o in objs.values()]).reshape(-1, 3)
    targets = np.concatenate([points, above])
    b = scene.binding
    from ..robots.ik import RobotIK  # mink: only when the reach is mapped

    ik = RobotIK(scene.robot)
    homes = ik.forward(b.home)
    best = np.full(len(targets), np.inf)
    for arm in range(len(b.arms)):
        for i, p in enumerate(targets):
            pos, _ = b.world_to_base(p)
            goal = [(pos if k == arm else hp, hq) for k, (hp, hq) in enumerate(homes)]
            q = ik.solve(b.home, goal, iterations=REACH_ITERATIONS)
            got = ik.forward(q)[arm][0]
            best[i] = min(best[i], float(np.linalg.norm(got - pos)))
    n = len(points)
    ok = best <= REACH_TOL
    return Reach(points, ok[:n], best[:n], {name: bool(ok[n + k]) for k, name in enumerate(objs)}, grid)
