"""Splat rendering on the GPU: the Warp rasterizer against gsplat's CUDA rasterizer, same splats.

    python bench/splat_gpu.py --scene100k splat_scene_100k.npz --scene50k splat_scene_50k.npz --out gpu.json

Scenes come from bench/splat_scene.py (the pick_cube twin as splats bound to its bodies, one body pose
set per world). Two figures:

1. one 224x224 frame of the 100k-splat scene: ms per frame, ours vs ``gsplat.rasterization``
   (classic mode, SH degree of the scene, packed=False, same near/far/eps2d) given the same splats
   already posed in the world, and the PSNR between the two images;
2. batched 128x128 frames of the ~50k-splat scene, one camera per world, W worlds in one call: frames/s
   (ours poses the bodies in the kernel; gsplat gets each world's posed splats as a batch).

Our timings include the per-call host work (uploads of poses and views, the one read-back of the
intersection count); gsplat's include its Python wrapper. Both are timed with the GPU synchronised.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from splat_scene import load, views

if TYPE_CHECKING:
    import torch

    from dostwins.render.binding import PosedSplats
    from dostwins.render.splats import Splats


def timed(fn: Callable[[], object], reps: int, sync: Callable[[], object]) -> float:
    fn()
    sync()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def stage_times(fn: Callable[[], object], reps: int) -> dict[str, float]:
    """Median ms of each kernel launch, scan and sort of ``fn`` (the GPU synchronised around each)."""
    import warp as wp

    import dostwins.render.raster as R

    acc: dict[str, list[float]] = {}
    launch, sort, scan = wp.launch, wp.utils.radix_sort_pairs, wp.utils.array_scan

    def timed(name: str, f: Callable[..., Any]) -> Callable[..., Any]:
        def g(*args, **kw) -> Any:
            wp.synchronize()
            t = time.perf_counter()
            res = f(*args, **kw)
            wp.synchronize()
            acc.setdefault(name, []).append(time.perf_counter() - t)
            return res
        return g

    R.wp.launch = lambda kernel, *x, **k: timed(kernel.key, launch)(kernel, *x, **k)
    wp.utils.radix_sort_pairs, wp.utils.array_scan = timed("sort", sort), timed("scan", scan)
    try:
        for _ in range(reps):
            fn()
    finally:
        R.wp.launch, wp.utils.radix_sort_pairs, wp.utils.array_scan = launch, sort, scan
    return {k: round(float(np.median(v)) * 1e3, 4) for k, v in acc.items()}


def posed(local: Splats, body: np.ndarray, xpos: np.ndarray, xquat: np.ndarray) -> Splats | PosedSplats:
    from dostwins.render.binding import SplatBinding

    names = ("world",) + tuple(f"b{i}" for i in range(1, xpos.shape[-2]))
    b = SplatBinding(local, body, names)
    if xpos.ndim == 2:
        return b.posed(xpos, xquat)
    return b.posed_batch(xpos, xquat)


def gsplat_inputs(torch: ModuleType, means: np.ndarray, quats: np.ndarray, scales: np.ndarray, opac: np.ndarray,
                  sh: np.ndarray, vm: np.ndarray, K: np.ndarray, device: str) -> tuple[torch.Tensor, ...]:
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)  # noqa: E731
    return t(means), t(quats), t(scales), t(opac), t(sh), t(vm), t(K)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene100k", type=Path, required=True)
    p.add_argument("--scene50k", type=Path, required=True)
    p.add_argument("--worlds", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--gsplat-worlds", type=int, default=256, help="largest batch given to gsplat")
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--out", type=Path)
    p.add_argument("--device", default="cuda:0", help="Warp device (cpu: a dry run of our side only)")
    p.add_argument("--stages", action="store_true", help="also time each stage of one 224x224 frame")
    a = p.parse_args()
    import torch
    import warp as wp

    if a.device == "cpu":
        def rasterization(*args, **kw) -> tuple[torch.Tensor]:  # dry run: no peer off the GPU
            return (torch.zeros(1, args[7], args[8], 3),)
    else:
        from gsplat import rasterization

    from dostwins.render.raster import SplatRasterizer

    wp.init()
    dev = a.device
    out: dict = {"gpu": torch.cuda.get_device_name(0) if dev != "cpu" else "cpu"}
    sync = wp.synchronize

    # ---- 1. one 224x224 frame, 100k splats
    local, body, xpos, xquat, cam_rot, cam_pos, K = load(a.scene100k)
    W = H = 224
    v = views(cam_rot, cam_pos, K, 1, W, H, (224, 224))
    r = SplatRasterizer(local, body=body, device=dev)
    ours = timed(lambda: r.render(v, W, H, body_pos=xpos[0], body_quat=xquat[0], to_host=False), a.reps, sync)
    f = r.render(v, W, H, body_pos=xpos[0], body_quat=xquat[0])
    world = posed(local, body, xpos[0], xquat[0])
    vm = np.eye(4)
    vm[:3, :3], vm[:3, 3] = cam_rot, -cam_rot @ cam_pos
    Km = np.array([[v.intrinsics[0, 0], 0, v.intrinsics[0, 2]], [0, v.intrinsics[0, 1], v.intrinsics[0, 3]], [0, 0, 1]])
    g = gsplat_inputs(torch, world.means, world.quats, world.scales, world.opacities, world.sh, vm[None], Km[None], dev)

    def run_gsplat() -> tuple:
        return rasterization(*g[:5], g[5], g[6], W, H, sh_degree=world.sh_degree, packed=False)

    peer = timed(run_gsplat, a.reps, torch.cuda.synchronize if dev != "cpu" else lambda: None)
    img = run_gsplat()[0][0].clamp(0, 1).cpu().numpy()
    mse = float(np.mean((np.clip(f.rgb[0], 0, 1) - img) ** 2))
    psnr = math.inf if mse == 0 else 10 * math.log10(1 / mse)
    if a.stages:
        out["stages_ms"] = stage_times(lambda: r.render(v, W, H, body_pos=xpos[0], body_quat=xquat[0], to_host=False),
                                       a.reps)
        print("stages (ms):", out["stages_ms"], flush=True)
    out["frame224"] = {"splats": len(local), "ours_ms": ours * 1e3, "gsplat_ms": peer * 1e3,
                       "ratio_ours_over_gsplat": ours / peer, "psnr_db": psnr, "intersections": f.intersections}
    print(f"224x224, {len(local)} splats: ours {ours * 1e3:.3f} ms, gsplat {peer * 1e3:.3f} ms "
          f"(ours/gsplat {ours / peer:.2f}x), PSNR {psnr:.1f} dB", flush=True)

    # ---- 2. batched 128x128 frames, ~50k splats, one camera per world
    local, body, xpos, xquat, cam_rot, cam_pos, K = load(a.scene50k)
    W = H = 128
    r = SplatRasterizer(local, body=body, device=dev)
    out["batch128"] = []
    for nw in a.worlds:
        nw = min(nw, len(xpos))
        v = views(cam_rot, cam_pos, K, nw, W, H, (224, 224))
        t = timed(lambda: r.render(v, W, H, body_pos=xpos[:nw], body_quat=xquat[:nw], to_host=False),
                  max(5, a.reps // 5), sync)
        row = {"worlds": nw, "splats": len(local), "ours_s": t, "ours_frames_per_s": nw / t}
        if nw <= a.gsplat_worlds:
            ps = posed(local, body, xpos[:nw], xquat[:nw])
            Kb = np.array([[v.intrinsics[0, 0], 0, v.intrinsics[0, 2]], [0, v.intrinsics[0, 1], v.intrinsics[0, 3]],
                           [0, 0, 1]])
            gb = gsplat_inputs(torch, ps.means, ps.quats, np.broadcast_to(ps.scales, ps.means.shape),
                               np.broadcast_to(ps.opacities, ps.means.shape[:2]), ps.sh,
                               np.broadcast_to(vm, (nw, 1, 4, 4)), np.broadcast_to(Kb, (nw, 1, 3, 3)), dev)
            tg = timed(lambda: rasterization(*gb[:5], gb[5], gb[6], W, H, sh_degree=local.sh_degree, packed=False),
                       max(5, a.reps // 5), torch.cuda.synchronize if dev != "cpu" else lambda: None)
            row.update({"gsplat_s": tg, "gsplat_frames_per_s": nw / tg})
            del gb
            torch.cuda.empty_cache()
        out["batch128"].append(row)
        print(json.dumps(row), flush=True)
    if a.out:
        a.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
