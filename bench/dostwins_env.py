"""DOS-Twins env speed: control steps vs raw mj_step, rendered steps/s, collection throughput.

    .venv/bin/python bench/dostwins_env.py [--steps 400] [--episodes 8]

1. Env step (one control step = physics substeps + controller, no rendering) against a raw ``mj_step``
   loop of the same compiled model covering the same simulated time, in the same process, alternating
   rounds (median); the peer applies the same controls the env applied, so both simulate the same
   motion and contacts. Two raw peers: a Python loop calling ``mj_step`` once per physics step, and
   ``mj_step(m, d, nstep)`` (the loop in C). The joint controller is the figure of the issue (>= 0.8x);
   ee_delta adds a differential-IK solve per control step and is reported beside it.
2. Rendered env steps/s with two 224x224 cameras on one core (Mesa's llvmpipe limited to one thread).
3. Collection throughput of `dostwins collect` for pick_cube (episodes/min) with 1 and 2 workers.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before mujoco)
import mujoco  # noqa: E402


def env_vs_raw(task: str, robot: str, controller: str, steps: int, rounds: int) -> dict:
    """The peer replays the controls the env applied, so both simulate the same motion and contacts."""
    from dostwins.env import TwinEnv

    env = TwinEnv(task, robot=robot, controller=controller, render=False)
    env.reset(0)
    expert = env.expert()
    actions, ctrls = [], []
    for _ in range(steps):  # a realistic action stream: the expert's
        a = expert.act(env)
        actions.append(a)
        env.step(a)
        ctrls.append(env.data.ctrl.copy())
    m = env.model
    nsub = env.substeps
    out = {"env": [], "raw_loop": [], "raw_nstep": []}
    for _ in range(rounds):
        env.reset(0)
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        out["env"].append(time.perf_counter() - t0)
        for key in ("raw_loop", "raw_nstep"):
            env.reset(0)
            d = env.data
            t0 = time.perf_counter()
            for c in ctrls:
                d.ctrl[:] = c
                if key == "raw_loop":
                    for _ in range(nsub):
                        mujoco.mj_step(m, d)
                else:
                    mujoco.mj_step(m, d, nstep=nsub)
            out[key].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in out.items()}
    return {"task": task, "robot": robot, "controller": controller, "control_steps": steps, "substeps": nsub,
            "env_steps_per_s": steps / med["env"], "ratio_vs_raw_loop": med["raw_loop"] / med["env"],
            "ratio_vs_raw_nstep": med["raw_nstep"] / med["env"]}


def rendered(task: str, robot: str, steps: int) -> dict:
    """Run in a child with llvmpipe on one thread (the env var must be set before GL starts)."""
    code = f"""
import json, time, sys
sys.path.insert(0, {str(REPO)!r})
from dexvla.data.imagesize import ImageSize
from dostwins.env import TwinEnv
env = TwinEnv({task!r}, robot={robot!r}, controller="joint", image_size=ImageSize(height=224, width=224))
env.reset(0); ex = env.expert()
acts = []
for _ in range({steps}):
    a = ex.act(env); acts.append(a); env.step(a)
env.reset(0)
t0 = time.perf_counter()
for a in acts:
    obs, *_ = env.step(a)
dt = time.perf_counter() - t0
env2 = TwinEnv({task!r}, robot={robot!r}, controller="joint", render=False)
env2.reset(0)
t1 = time.perf_counter()
for a in acts:
    env2.step(a)
dt2 = time.perf_counter() - t1
print(json.dumps({{"views": list(obs["images"]), "sizes": [list(v.shape) for v in obs["images"].values()],
                  "rendered_steps_per_s": len(acts) / dt, "unrendered_steps_per_s": len(acts) / dt2}}))
"""
    env = {**os.environ, "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def collection(episodes: int, workers: int, work: Path) -> dict:
    from dostwins.collect import CollectConfig, collect

    out = work / f"collect_{workers}"
    if out.exists():
        shutil.rmtree(out)
    rep = collect(CollectConfig(task="pick_cube", episodes=episodes, seed=100), out, workers=workers, progress=False)
    return {"workers": workers, "episodes": rep.attempted, "succeeded": rep.succeeded, "seconds": rep.seconds,
            "episodes_per_min": rep.attempted / rep.seconds * 60}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300, help="control steps per timing round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=8, help="episodes per collection run")
    p.add_argument("--work", type=Path, default=REPO / ".bench" / "dostwins")
    args = p.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"cpu threads available: {len(os.sched_getaffinity(0))}")
    print("1. env step vs raw mj_step (same model, same simulated time, no rendering)")
    for task, robot, ctrl in (("pick_cube", "panda", "joint"), ("pick_cube", "panda", "ee_delta"),
                              ("stack_cube", "ur5e", "joint"), ("aloha_handover", "aloha", "joint")):
        steps = min(args.steps, 80) if task == "pick_cube" else args.steps
        r = env_vs_raw(task, robot, ctrl, steps, args.rounds)
        print(f"   {task:15s} {robot:6s} {ctrl:9s} {r['env_steps_per_s']:7.0f} control steps/s "
              f"({r['substeps']} substeps)   env/raw-loop {r['ratio_vs_raw_loop']:.2f}x   "
              f"env/raw-nstep {r['ratio_vs_raw_nstep']:.2f}x")
    print("2. rendered env steps/s, two 224x224 cameras, one core (LP_NUM_THREADS=1)")
    for task, robot in (("pick_cube", "panda"), ("pick_cube", "widowx"), ("aloha_handover", "aloha")):
        r = rendered(task, robot, 60)
        print(f"   {task:15s} {robot:6s} views {r['views']}: {r['rendered_steps_per_s']:.1f} steps/s rendered, "
              f"{r['unrendered_steps_per_s']:.0f} without rendering")
    print(f"3. collection throughput, pick_cube (panda, ee_delta, 2 views 224x224), {args.episodes} episodes")
    for w in (1, 2):
        r = collection(args.episodes, w, args.work)
        print(f"   {w} worker(s): {r['episodes_per_min']:.1f} episodes/min ({r['succeeded']}/{r['episodes']} "
              f"succeeded, {r['seconds']:.1f} s)")


if __name__ == "__main__":
    main()
