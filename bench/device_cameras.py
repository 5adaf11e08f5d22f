"""Policy cameras of many worlds rendered on the device (DeviceCameras: MuJoCo Warp's ray tracer for mesh cameras, the
splat rasterizer for splat ones, images kept there) against the host's renderer of one twin (as the CPU evaluator
renders them), frames per second.

    python bench/device_cameras.py --worlds 256 1024 4096 --size 128 --out bench/results_device_cameras.json
    python bench/device_cameras.py --mode splat --worlds 256 1024 --out bench/results_device_splats.json

Each world holds its own episode's layout (seed = world). A frame = one camera's image of one world; every view of
the task (pick_cube: front and wrist). The device time covers camera and light poses, the BVH refit, the ray tracing
and the unpack into uint8 (nworld, H, W, 3) arrays, synchronised; no image is copied to the host. The host time is
``TwinRenderer.rgb`` of each view of one twin (MuJoCo's OpenGL through EGL or OSMesa, pixels read back), at the same
size. ``--mode splat``: every camera in splat mode, on the device the rasterizer composited on the ray-traced floor,
on the host ``TwinRenderer``'s splat render (its rasterizer on Warp's CPU device, the floor by OpenGL). Prints
frames/s of each and the ratio (device / host).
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from splat_gpu import stage_times  # noqa: E402


def host_fps(task: str, size: int, frames: int, mode: str) -> float:
    from dexvla.data.imagesize import ImageSize
    from dostwins.env import TwinEnv

    env = TwinEnv(task, controller="joint", image_size=ImageSize(height=size, width=size), render_mode=mode,
                  render_device="cpu")
    env.reset(seed=0)
    cams = [cam for cam, _ in env.views.values()]
    for cam in cams:  # warm up the GL context
        env.renderer.rgb(env.data, cam)
    t0 = time.perf_counter()
    for _ in range(frames):
        for cam in cams:
            env.renderer._last = None  # no cached frame
            env.renderer.rgb(env.data, cam)
    return frames * len(cams) / (time.perf_counter() - t0)


def device_fps(task: str, worlds: int, size: int, repeats: int, device: str | None, mode: str,
               stages: bool = False) -> dict[str, Any]:
    """Frames/s of every view of ``worlds`` worlds rendered in one call; ``stages``: also the median ms of each of the
    splat rasterizer's kernels, sort and scan in one call (``stages_ms``; the GPU synchronised around each)."""
    import warp as wp

    from dexvla.data.imagesize import ImageSize
    from dostwins.sim import TwinBatch
    from dostwins.sim.device_cameras import DeviceCameras

    batch = TwinBatch(task, worlds, backend="mjwarp", device=device, render=False, controller="joint",
                      image_size=ImageSize(height=size, width=size), render_mode=mode)
    try:
        batch.reset({w: w for w in range(worlds)})
        cams = DeviceCameras(batch.physics, render_mode=mode)
        cams.render()  # compile
        dev = batch.physics.device
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        for _ in range(repeats):
            cams.render()
        wp.synchronize_device(dev)
        s = (time.perf_counter() - t0) / repeats
        by_stage = stage_times(cams.render, max(3, repeats // 2)) if stages else None
    finally:
        batch.close()
    out = {"worlds": worlds, "views": list(cams.views), "device": str(dev), "ms_per_render": 1000 * s,
           "frames_per_s": worlds * len(cams.views) / s}
    if by_stage is not None:
        out["stages_ms"] = by_stage
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="pick_cube")
    ap.add_argument("--worlds", nargs="+", type=int, default=[256, 1024, 4096])
    ap.add_argument("--size", type=int, default=128, help="image height and width (pixels)")
    ap.add_argument("--mode", choices=("mesh", "splat"), default="mesh", help="every camera's render mode")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--host-frames", type=int, default=50,
                    help="host renders timed per view (0: no host figure, for a machine without OpenGL)")
    ap.add_argument("--device", default=None, help="Warp device (default: cuda when there is one)")
    ap.add_argument("--stages", action="store_true",
                    help="also time each kernel, sort and scan of the splat rasterizer in one render (splat mode)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.stages and args.mode != "splat":
        ap.error("--stages times the splat rasterizer's stages: use it with --mode splat")
    host = host_fps(args.task, args.size, args.host_frames, args.mode) if args.host_frames > 0 else None
    if host:
        print(f"host {args.mode} render, one twin: {host:.0f} frames/s at {args.size}x{args.size}", flush=True)
    results = []
    for n in args.worlds:
        r = device_fps(args.task, n, args.size, args.repeats, args.device, args.mode, args.stages)
        r["vs_host"] = r["frames_per_s"] / host if host else None
        results.append(r)
        print(f"{n:6d} worlds on {r['device']}: {r['frames_per_s']:.0f} frames/s ({r['ms_per_render']:.2f} ms per "
              "render of all)" + (f", {r['vs_host']:.1f}x the host" if host else ""), flush=True)
        if "stages_ms" in r:
            print("        stages (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in r["stages_ms"].items()), flush=True)
        if args.out:
            args.out.write_text(json.dumps({"bench": "device_cameras", "date": time.strftime("%Y-%m-%d"),
                                            "machine": platform.node(), "cpus": os.cpu_count(), "task": args.task,
                                            "mode": args.mode, "size": args.size, "host_frames_per_s": host,
                                            "results": results},
                                           indent=1) + "\n")


if __name__ == "__main__":
    main()
