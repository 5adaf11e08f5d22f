"""One expert episode run twice: in a lone TwinEnv on MuJoCo C and as world 0 of a TwinBatch, compared per phase."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dostwins.env import TwinEnv
from dostwins.scene.build import ROBOT_PREFIX
from dostwins.sim import TwinBatch
from dostwins.tasks.batched_expert import ExpertBatch

# tolerances by phase: "free" until the robot first touches anything, "contact" after; float32 physics through
# contacts drifts more than in free motion, and grasps amplify it. Measured on Warp's CPU device, 2026-12-17
# (seeds 0, 1, 5; joint and ee_abs controllers): free <= 1.2e-6 rad and 2e-5 m on every task; contact up to
# 2.9e-4 rad / 2.2e-3 m (pick_cube, stack_cube, set_plates, push_buttons). The two-arm handover (0.13 rad) and the
# three grasps in a row of fruits_in_basket (0.16 rad, 0.10 m) are compared by their outcome after contact.
FREE_TOL = (1e-4, 1e-4)  # rad (arm joints), m (object positions)
CONTACT_TOL = {"aloha_handover": None, "fruits_in_basket": None}
DEFAULT_CONTACT_TOL = (5e-3, 5e-3)


@dataclass
class Trace:
    arm: np.ndarray  # (steps, joints)
    objects: np.ndarray  # (steps, objects, 3)
    touched: np.ndarray  # (steps,) the robot touches an object
    success: bool


def _robot_touches(env: TwinEnv) -> bool:
    """Whether the robot touches anything (an object, the table) now."""
    m, d = env.model, env.data
    if d.ncon == 0:
        return False
    robot = np.array([m.body(b).name.startswith(ROBOT_PREFIX) for b in range(m.nbody)])
    pairs = robot[m.geom_bodyid[d.contact.geom[: d.ncon]]]
    return bool((pairs[:, 0] != pairs[:, 1]).any())


def _record(env: TwinEnv, rows: list) -> None:
    b = env.scene.binding
    touch = _robot_touches(env)
    rows.append((b.joint_positions(env.data).copy(),
                 np.array([env.scene.object_pose(env.data, n)[0] for n in env.scene.objects]).reshape(-1, 3), touch))


def _trace(rows: list, success: bool) -> Trace:
    return Trace(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                 success)


def cpu_episode(task: str, seed: int, steps: int | None = None, **kw) -> Trace:
    env = TwinEnv(task, render=False, **kw)
    env.reset(seed=seed)
    ex, rows, info = env.expert(), [], {"success": False}
    for _ in range(steps or env.task.horizon):
        _obs, _r, term, _trunc, info = env.step(ex.act(env))
        _record(env, rows)
        if term:
            break
    return _trace(rows, info["success"])


def batch_episodes(batch: TwinBatch, seeds: list[int], steps: int | None = None) -> list[Trace]:
    """World i's episode with seed ``seeds[i]``, every world's expert one :class:`ExpertBatch` (as collection runs
    them)."""
    batch.reset(dict(enumerate(seeds)))
    experts = ExpertBatch(batch.worlds)
    for i in range(len(seeds)):
        experts.begin(i)
    rows: list[list] = [[] for _ in seeds]
    success = [False] * len(seeds)
    live = set(range(len(seeds)))
    for _ in range(steps or batch.worlds[0].task.horizon):
        if not live:
            break
        actions, failed = experts.act(sorted(live))
        if failed:
            i, e = next(iter(failed.items()))
            raise RuntimeError(f"world {i}'s expert (seed {seeds[i]}) raised") from e
        out = batch.step(actions)
        for i, (_obs, _r, term, trunc, info) in out.items():
            _record(batch.worlds[i], rows[i])
            success[i] = info["success"]
            if term or trunc:
                live.discard(i)
    return [_trace(r, s) for r, s in zip(rows, success, strict=True)]


def phase_errors(ref: Trace, got: Trace) -> dict[str, tuple[float, float]]:
    """phase -> (largest arm joint error, largest object position error) over the steps both ran."""
    n = min(len(ref.arm), len(got.arm))
    first = int(np.argmax(ref.touched[:n])) if ref.touched[:n].any() else n  # the first step in contact
    out = {}
    for phase, sl in (("free", slice(0, first)), ("contact", slice(first, n))):
        if sl.stop > sl.start:
            arm = float(np.abs(ref.arm[sl] - got.arm[sl]).max())
            obj = float(np.abs(ref.objects[sl] - got.objects[sl]).max()) if ref.objects.size else 0.0
            out[phase] = (arm, obj)
    return out


def assert_parity(ref: Trace, got: Trace, task: str, label: str = "") -> None:
    """World ``got`` tracks ``ref`` within the phase tolerances above, with the same outcome."""
    label = label or task
    tols = {"free": FREE_TOL, "contact": CONTACT_TOL.get(task, DEFAULT_CONTACT_TOL)}
    for phase, (arm, obj) in phase_errors(ref, got).items():
        if tols[phase] is None:
            continue
        arm_tol, obj_tol = tols[phase]
        assert arm <= arm_tol, f"{label}: arm joints {arm:.2e} rad off in {phase} motion (tolerance {arm_tol})"
        assert obj <= obj_tol, f"{label}: objects {obj:.2e} m off in {phase} motion (tolerance {obj_tol})"
    assert got.success == ref.success, f"{label}: success {got.success} on the batch, {ref.success} on MuJoCo C"
