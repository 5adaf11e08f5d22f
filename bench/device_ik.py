"""The end-effector controllers' IK for many worlds: DeviceIK (Warp kernels) against the host's BatchedIK (numpy and
MuJoCo C per row), the same problems, time per solve of all worlds.

    python bench/device_ik.py --worlds 64 1024 4096 --out bench/results_device_ik.json

Each problem: every world's arm starts near home (0.05 rad spread) with tool targets 2 cm and 0.1 rad off (the
size of an ee_abs control step), 20 iterations at most, as ``RobotIK.solve``. DeviceIK runs on the mjwarp backend's
device (``cuda`` when Warp sees one), its launches captured as a graph and replayed (what ``DeviceStep`` does); the
time includes a synchronize. The results are checked against the host's (largest joint difference reported).
Prints per robot and worlds: ms per solve host and device, and the ratio (host / device).
"""

from __future__ import annotations

import argparse
import copy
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


def problem(ik: Any, worlds: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN401
    from dostwins import geometry

    rng = np.random.default_rng(seed)
    home = np.concatenate([a.home for a in ik.robot.arms])
    q0 = home + rng.normal(0, 0.05, (worlds, len(home)))
    tools = [ik.forward(q) for q in q0]
    pos = np.array([[p + rng.normal(0, 0.02, 3) for p, _q in t] for t in tools])
    quat = np.array([[geometry.quat_mul(geometry.rotvec_to_quat(rng.normal(0, 0.1, 3)), q) for _p, q in t]
                     for t in tools])
    return q0, pos, quat


def run(robot: str, worlds: int, repeats: int, host_rows: int, seed: int = 0) -> dict[str, Any]:
    import warp as wp

    from dostwins.robots.batched_ik import BatchedIK
    from dostwins.robots.ik import RobotIK
    from dostwins.robots.registry import get_robot
    from dostwins.sim.device_ik import DeviceIK
    from dostwins.sim.replay import GraphReplay

    ik = RobotIK(get_robot(robot))
    q0, pos, quat = problem(ik, worlds, seed)
    dev = DeviceIK([ik] * worlds)  # one robot model for every world: the device holds one copy
    # the host solve's time grows with its rows: timed on host_rows of them, scaled to all worlds
    rows = min(worlds, host_rows)
    host = BatchedIK([copy.deepcopy(ik) for _ in range(rows)])
    t0 = time.perf_counter()
    want = host.solve(q0[:rows], pos[:rows], quat[:rows])
    host_ms = 1000 * (time.perf_counter() - t0) * worlds / rows
    replay = GraphReplay(dev.device)
    with wp.ScopedDevice(dev.device):
        q_in, out = wp.array(q0.astype(np.float32), dtype=float), wp.zeros(q0.shape, dtype=float)
        p, q = wp.array(pos.astype(np.float32), dtype=wp.vec3), wp.array(quat.astype(np.float32), dtype=wp.quat)
        skip = wp.zeros(worlds, dtype=int)
        launches = lambda: dev.launch(q_in, p, q, skip, out)  # noqa: E731
        for _ in range(2):  # compile; capture
            replay.run("ik", launches)
        wp.synchronize_device(dev.device)
        t0 = time.perf_counter()
        for _ in range(repeats):
            replay.run("ik", launches)
        wp.synchronize_device(dev.device)
        dev_ms = 1000 * (time.perf_counter() - t0) / repeats
        got = out.numpy()
    diff = float(np.abs(got[:rows] - want).max())
    return {"robot": robot, "worlds": worlds, "device": str(dev.device), "host_ms_per_solve": host_ms,
            "host_rows_timed": rows, "device_ms_per_solve": dev_ms, "ratio": host_ms / dev_ms,
            "device_world_solves_per_s": worlds / (dev_ms / 1000), "largest_joint_difference": diff,
            "unsettled": int(dev.unsettled.numpy()[0])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", nargs="+", default=["panda", "aloha"])
    ap.add_argument("--worlds", nargs="+", type=int, default=[64, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=20, help="device solves timed per case")
    ap.add_argument("--host-rows", type=int, default=256, help="rows the host solve is timed on (scaled to all)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args()
    results = []
    for robot in args.robots:
        for n in args.worlds:
            r = run(robot, n, args.repeats, args.host_rows)
            results.append(r)
            print(f"{robot:6s} {n:6d} worlds on {r['device']}: host {r['host_ms_per_solve']:9.2f} ms, device "
                  f"{r['device_ms_per_solve']:8.3f} ms, ratio {r['ratio']:7.1f}x, largest difference "
                  f"{r['largest_joint_difference']:.1e} rad", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"bench": "device_ik", "date": time.strftime("%Y-%m-%d"),
                                        "machine": platform.node(), "cpus": os.cpu_count(), "results": results},
                                       indent=1) + "\n")


if __name__ == "__main__":
    main()
