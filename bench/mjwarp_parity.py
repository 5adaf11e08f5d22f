"""Expert success on MuJoCo Warp against MuJoCo C, task by task, and world 0's episode against MuJoCo C's.

    python bench/mjwarp_parity.py --seeds 200 --out results_mjwarp_parity.json

For each task: the scripted expert on seeds 0..N-1, once in lone twins on MuJoCo C (a process pool over the CPU
cores) and once as the N worlds of one ``TwinBatch(backend="mjwarp")`` on the GPU (the worlds' experts one batched
computation on the host, ``ExpertBatch``, as collection runs them). Reports both success rates, their difference in
percentage points (goal: within 2), how many seeds agree, and the phase errors of seed 0's episode
(tests/dostwins/sim/parity.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TASKS = ["pick_cube", "stack_cube", "fruits_in_basket", "set_plates", "push_buttons", "aloha_handover"]


def _cpu(args: tuple[str, int, str]) -> tuple[bool, int]:
    from tests.dostwins.sim.parity import cpu_episode

    task, seed, controller = args
    t = cpu_episode(task, seed, controller=controller)
    return t.success, len(t.arm)


def run_task(task: str, seeds: int, controller: str, device: str, pool: ProcessPoolExecutor) -> dict[str, Any]:
    from dostwins.sim import TwinBatch
    from tests.dostwins.sim.parity import batch_episodes, cpu_episode, phase_errors

    t0 = time.perf_counter()
    cpu = list(pool.map(_cpu, [(task, s, controller) for s in range(seeds)], chunksize=4))
    cpu_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = TwinBatch(task, seeds, backend="mjwarp", device=device, render=False, controller=controller)
    got = batch_episodes(batch, list(range(seeds)))
    gpu_s = time.perf_counter() - t0
    batch.close()
    ok_cpu = sum(s for s, _n in cpu)
    ok_gpu = sum(g.success for g in got)
    agree = sum(g.success == c[0] for g, c in zip(got, cpu, strict=True))
    errs = phase_errors(cpu_episode(task, 0, controller=controller), got[0])
    return {"task": task, "seeds": seeds, "controller": controller, "cpu_success": ok_cpu / seeds,
            "mjwarp_success": ok_gpu / seeds, "difference_pp": 100 * (ok_gpu - ok_cpu) / seeds,
            "seeds_agreeing": agree, "seed0_phase_errors": {k: {"arm_rad": a, "object_m": o}
                                                            for k, (a, o) in errs.items()},
            "cpu_pool_s": cpu_s, "mjwarp_batch_s": gpu_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--tasks", nargs="+", default=TASKS)
    ap.add_argument("--controller", default="joint")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import warp as wp

    from dostwins.render.raster import init_warp

    init_warp()
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M"), "device": wp.get_device(args.device).name,
                           "tasks": []}
    with ProcessPoolExecutor(args.workers) as pool:
        for task in args.tasks:
            r = run_task(task, args.seeds, args.controller, args.device, pool)
            res["tasks"].append(r)
            print(f"{task}: MuJoCo C {100 * r['cpu_success']:.1f}%, MJWarp {100 * r['mjwarp_success']:.1f}% "
                  f"({r['difference_pp']:+.1f} pp), {r['seeds_agreeing']}/{args.seeds} seeds agree; seed 0 "
                  f"{r['seed0_phase_errors']}; {r['cpu_pool_s']:.0f} s CPU pool, {r['mjwarp_batch_s']:.0f} s batch",
                  flush=True)
            if args.out:
                args.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
