"""Rendered steps/s of the built-in robots with their source visual meshes and with the decimated ones shipped
under assets/robot_meshes/ (dostwins.assets.robot_meshes), and the PSNR between the two renders.

    .venv/bin/python bench/robot_meshes.py [--steps 60] [--out bench/results_robot_meshes.json]

Each robot runs its task's scripted expert from the same seed twice, first with DOSTWINS_ROBOT_MESHES=full (the
source meshes), then with the decimated meshes; collision meshes are the same, so both runs pass through the same
states and their frames compare one to one. A step is one control step with every view rendered (224x224, the
scene's mesh renderer: Mesa llvmpipe on a CPU machine). PSNR is over all views and steps (8-bit RGB).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before mujoco)

ROBOTS = {"panda": "pick_cube", "ur5e": "pick_cube", "widowx": "pick_cube", "aloha": "aloha_handover"}


def run(robot: str, task: str, steps: int, mode: str) -> tuple[float, list[np.ndarray], int]:
    from dostwins.assets.robot_meshes import ENV
    from dostwins.env import TwinEnv

    if mode == "full":
        os.environ[ENV] = "full"
    else:
        os.environ.pop(ENV, None)
    env = TwinEnv(task, robot=robot)
    env.reset(0)
    expert = env.expert()
    frames: list[np.ndarray] = []
    env.step(expert.act(env))  # renderers made, caches warm
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(expert.act(env))
        frames += [obs["images"][v] for v in sorted(obs["images"])]
    dt = time.perf_counter() - t0
    return steps / dt, frames, int(env.model.nmeshface)


def psnr(a: list[np.ndarray], b: list[np.ndarray]) -> float | None:
    """PSNR in dB over all frames; None for identical frames (a robot with nothing decimated)."""
    from dostwins.calib.appearance import psnr as frames_psnr

    db = frames_psnr(a, b)
    return None if math.isinf(db) else round(db, 2)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=60, help="rendered control steps per run (default 60)")
    p.add_argument("--robots", nargs="+", default=list(ROBOTS), help=f"robots (default {' '.join(ROBOTS)})")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results_robot_meshes.json",
                   help="results JSON (default bench/results_robot_meshes.json)")
    args = p.parse_args()
    results = []
    for robot in args.robots:
        task = ROBOTS[robot]
        full_sps, full_frames, full_faces = run(robot, task, args.steps, "full")
        dec_sps, dec_frames, dec_faces = run(robot, task, args.steps, "decimated")
        r = {"robot": robot, "task": task, "steps": args.steps, "views": len(full_frames) // args.steps,
             "mesh_faces_full": full_faces, "mesh_faces_decimated": dec_faces,
             "steps_per_s_full": round(full_sps, 2), "steps_per_s_decimated": round(dec_sps, 2),
             "speedup": round(dec_sps / full_sps, 2), "psnr_db": psnr(full_frames, dec_frames)}
        print(json.dumps(r))
        results.append(r)
    out = {"bench": "robot_meshes", "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "size": [224, 224], "command": " ".join(["bench/robot_meshes.py", *sys.argv[1:]]), "results": results}
    args.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
