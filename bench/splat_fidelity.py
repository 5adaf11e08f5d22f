"""Mesh -> splat fidelity (issue 15): PSNR of the splat render against the mesh render of the same scene, camera
and state, at 224x224, with the splat count and the CPU render time of one splat frame.

    .venv/bin/python bench/splat_fidelity.py [--label after] [--out bench/results_splat_fidelity.json]
                                             [--images DIR]

Cases: pick_cube front and wrist, fruits_in_basket front, each reset with seed 0 (as `dostwins render SCENE --mode
mesh|splat` renders them). The render time is the median (and the least) of ``--repeats`` splat frames after a
first (warm-up) frame, on the Warp CPU device; the build time (making the splats and uploading them) is reported
apart. Results are merged into the JSON under ``--label`` (run once at the starting commit with ``--label before``,
then ``after``; a copy of this script in another checkout's bench/ times that checkout's code the same way).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before mujoco)

CASES = (("pick_cube", "front"), ("pick_cube", "wrist"), ("fruits_in_basket", "front"))
SIZE = (224, 224)


def measure(scene_name: str, view: str, images: Path | None, repeats: int) -> dict:
    import mujoco
    import numpy as np

    from dexvla.data.imagesize import ImageSize
    from dostwins.calib.appearance import psnr
    from dostwins.cli import _scene_path
    from dostwins.render.twin import TwinRenderer
    from dostwins.scene.build import Scene
    from dostwins.scene.spec import load_scene

    scene = Scene(load_scene(_scene_path(scene_name)))
    camera = scene.camera_name(view)
    data = mujoco.MjData(scene.model)
    scene.reset(data, np.random.default_rng(0))
    size = ImageSize(height=SIZE[1], width=SIZE[0])
    mesh = TwinRenderer(scene, {camera: size}, "mesh")
    ref = mesh.render(data, camera)
    mesh.close()
    t0 = time.perf_counter()
    splat = TwinRenderer(scene, {camera: size}, "splat", device="cpu")
    build_s = time.perf_counter() - t0
    img = splat.render(data, camera)
    times = []
    for _ in range(repeats):
        splat._last = None  # the renderer caches the last frame of an unchanged state
        t0 = time.perf_counter()
        img = splat.render(data, camera)
        times.append(time.perf_counter() - t0)
    count = splat.splat_count
    splat.close()
    if images is not None:
        from PIL import Image

        images.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.concatenate([ref, img], axis=1)).save(images / f"{scene_name}_{view}.png")
    return {"scene": scene_name, "view": view, "size": list(SIZE), "psnr_db": round(psnr([img], [ref]), 2),
            "splats": count, "render_s": round(statistics.median(times), 4), "render_min_s": round(min(times), 4),
            "repeats": repeats, "build_s": round(build_s, 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--label", default="after", help="key the results are stored under (default: after)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results_splat_fidelity.json",
                   help="JSON to merge the results into (default: bench/results_splat_fidelity.json)")
    p.add_argument("--images", type=Path, help="also write mesh | splat image pairs here (default: none)")
    p.add_argument("--repeats", type=int, default=15, help="splat frames timed per case (default: 15)")
    args = p.parse_args()
    if args.repeats < 1:
        p.error(f"--repeats must be at least 1, got {args.repeats}")
    rows = []
    for scene_name, view in CASES:
        row = measure(scene_name, view, args.images, args.repeats)
        print(f"{scene_name:18s} {view:6s} PSNR {row['psnr_db']:6.2f} dB  {row['splats']:7d} splats  "
              f"{row['render_s'] * 1000:7.1f} ms/frame (least {row['render_min_s'] * 1000:.1f})  "
              f"build {row['build_s']:.1f} s", flush=True)
        rows.append(row)
    out = json.loads(args.out.read_text()) if args.out.exists() else {}
    out["machine"] = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "device": "warp cpu",
                      "mesh_renderer": os.environ.get("MUJOCO_GL", "")}
    out[args.label] = rows
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{args.out}: {args.label}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
