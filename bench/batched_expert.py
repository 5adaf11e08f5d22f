"""Scripted experts of a batch of twins: each world's lone expert (``Expert.act``, as before) against one
``ExpertBatch`` for all worlds, time per batch step, 1 and 64 worlds.

    python bench/batched_expert.py --out bench/results_batched_expert.json

Both run from the same states: a ``TwinBatch`` on MuJoCo C (no rendering) stepped by the batch's actions for the
task's horizon; every step the lone experts act too, and their actions are checked equal to the batch's (to 1e-6).
Only the experts' calls are timed (physics is not). Prints per task, controller and worlds: ms per batch step lone
and batched, and the ratio (lone / batched).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(task: str, controller: str, worlds: int, seed: int = 0) -> dict[str, Any]:
    from dostwins.sim import TwinBatch
    from dostwins.tasks.batched_expert import ExpertBatch

    batch = TwinBatch(task, worlds, backend="mujoco", render=False, controller=controller)
    try:
        batch.reset({w: seed + w for w in range(worlds)})
        experts = ExpertBatch(batch.worlds)
        lone = []
        for w in range(worlds):
            experts.begin(w)
            lone.append(batch.worlds[w].expert())
        ids = list(range(worlds))
        lone_s, batched_s, worst = [], [], 0.0
        for _ in range(batch.worlds[0].task.horizon):
            t0 = time.perf_counter()
            actions, failed = experts.act(ids)
            batched_s.append(time.perf_counter() - t0)
            assert not failed, failed
            t0 = time.perf_counter()
            want = [lone[w].act(batch.worlds[w]) for w in ids]
            lone_s.append(time.perf_counter() - t0)
            worst = max(worst, max(float(np.abs(actions[w] - a).max()) for w, a in zip(ids, want, strict=True)))
            batch.step(actions)
        assert worst <= 1e-6, f"{task} {controller} {worlds} worlds: actions {worst:g} off the lone experts'"
        lone_ms, batched_ms = 1000 * float(np.mean(lone_s)), 1000 * float(np.mean(batched_s))
        return {"task": task, "controller": controller, "worlds": worlds, "steps": len(lone_s),
                "lone_ms_per_step": lone_ms, "batched_ms_per_step": batched_ms, "ratio": lone_ms / batched_ms,
                "lone_us_per_world_step": 1000 * lone_ms / worlds,
                "batched_us_per_world_step": 1000 * batched_ms / worlds, "largest_action_difference": worst}
    finally:
        batch.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pick_cube", "aloha_handover"])
    ap.add_argument("--controllers", nargs="+", default=["ee_abs", "ee_delta", "joint"])
    ap.add_argument("--worlds", nargs="+", type=int, default=[1, 64])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpu": platform.processor() or platform.machine(),
                           "cpu_count": os.cpu_count(), "numpy": np.__version__,
                           "load_average_at_start": os.getloadavg()[0], "runs": []}  # a shared machine: say how busy
    for task in args.tasks:
        for controller in args.controllers:
            for worlds in args.worlds:
                r = run(task, controller, worlds)
                r["load_average"] = os.getloadavg()[0]
                res["runs"].append(r)
                print(f"{task} {controller} {worlds:3d} worlds: lone {r['lone_ms_per_step']:8.3f} ms/step, batched "
                      f"{r['batched_ms_per_step']:7.3f} ms/step: {r['ratio']:5.1f}x", flush=True)
                if args.out:
                    args.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
