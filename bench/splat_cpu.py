"""Splat rendering on one CPU core: the Warp rasterizer against gsplat's CPU reference path.

``python bench/splat_cpu.py [--splats 100000] [--size 224] [--reps 30]``

The scene is the pick_cube twin in splat mode (bench/splat_scene.py: every body's meshes as splats,
bound to the bodies), seen from its front camera. The process is pinned to one core; torch runs one
thread. The peer is gsplat's PyTorch reference path (projection, SH and tile intersection from
``gsplat.cuda._torch_impl``, compositing per tile with tensor ops: gsplat has no CPU compositor) on
the same splats posed in the world, float32: a correctness reference, not a speed peer (gsplat has no CPU
renderer to race; its reference path composites tile by tile in Python and is timed once, for scale). Prints our
frames/s (colour only, what a policy camera needs, and with the depth images too) and the PSNR between our image
and the reference's; the goal is an absolute one (30 FPS on one core), so no speed ratio is claimed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from splat_scene import build, views


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--splats", type=int, default=100_000)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--reps", type=int, default=30)
    p.add_argument("--peer-reps", type=int, default=1)
    p.add_argument("--core", type=int, help="the CPU core to pin to (default: the first one allowed)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument("--stages", action="store_true", help="also time each stage of a colour-only frame")
    a = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {a.core if a.core is not None else sorted(os.sched_getaffinity(0))[0]})
    import torch

    torch.set_num_threads(1)
    from dostwins.render.binding import SplatBinding
    from dostwins.render.raster import SplatRasterizer
    from dostwins.render.reference import render_reference
    from dostwins.render.splats import Splats

    z = build(a.splats, 1, (a.size, a.size))
    local = Splats(z["means"], z["quats"], z["scales"], z["opacities"], z["sh"])
    body, xpos, xquat = z["body"], z["xpos"][0], z["xquat"][0]
    v = views(z["cam_rot"], z["cam_pos"], z["K"], 1, a.size, a.size, (a.size, a.size))
    r = SplatRasterizer(local, body=body, device="cpu")
    f = r.render(v, a.size, a.size, body_pos=xpos, body_quat=xquat)  # compiles / loads the kernels
    def once(depth: bool) -> float:
        t = time.perf_counter()
        r.render(v, a.size, a.size, body_pos=xpos, body_quat=xquat, depth=depth)
        return time.perf_counter() - t

    times, times_depth = [], []
    for _ in range(a.reps):  # interleaved, so that both see the same machine
        times.append(once(False))  # colour only: what a policy camera needs
        times_depth.append(once(True))
    ours, ours_depth = float(np.median(times)), float(np.median(times_depth))
    stages = None
    if a.stages:
        from splat_gpu import stage_times

        stages = stage_times(lambda: r.render(v, a.size, a.size, body_pos=xpos, body_quat=xquat, depth=False),
                             a.reps)

    names = ["world"] + [f"b{i}" for i in range(1, len(xpos))]
    world = SplatBinding(local, body, tuple(names)).posed(xpos, xquat)
    vm = np.eye(4)
    vm[:3, :3], vm[:3, 3] = z["cam_rot"], -z["cam_rot"] @ z["cam_pos"]
    K = np.array([[v.intrinsics[0, 0], 0, v.intrinsics[0, 2]], [0, v.intrinsics[0, 1], v.intrinsics[0, 3]],
                  [0, 0, 1]])
    peer_times = []
    for _ in range(a.peer_reps):
        t = time.perf_counter()
        ref = render_reference(world, vm, K, a.size, a.size, dtype=torch.float32)
        peer_times.append(time.perf_counter() - t)
    peer = float(np.median(peer_times))
    mse = float(np.mean((np.clip(f.rgb, 0, 1) - np.clip(ref.rgb, 0, 1)) ** 2))
    psnr = math.inf if mse == 0 else 10 * math.log10(1 / mse)
    out = {"splats": len(local), "size": a.size, "intersections": f.intersections,
           "coverage": float(f.alpha.mean()), "ours_ms": ours * 1e3, "ours_fps": 1 / ours,
           "ours_ms_min": min(times) * 1e3, "ours_with_depth_ms": ours_depth * 1e3,
           "gsplat_cpu_ms": peer * 1e3, "gsplat_cpu_fps": 1 / peer,
           "psnr_db": psnr, "stages_ms": stages}
    print(f"{len(local)} splats, {a.size}x{a.size}, {f.intersections} tile intersections, "
          f"{out['coverage']:.0%} of pixels covered")
    print(f"warp rasterizer (1 core): {ours * 1e3:.1f} ms/frame = {1 / ours:.1f} FPS (best {min(times) * 1e3:.1f} ms); "
          f"with depth and median depth {ours_depth * 1e3:.1f} ms = {1 / ours_depth:.1f} FPS")
    if stages:
        print("stages (median ms):", ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    print(f"PSNR against gsplat's CPU reference path (a correctness reference, not a speed peer; it took "
          f"{peer:.1f} s/frame): {psnr:.1f} dB")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
