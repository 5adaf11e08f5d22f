"""`dostwins replay` figures: a twin-recorded episode replayed in the same twin, and how fast replay runs.

    .venv/bin/python bench/replay.py [--size 640 480] [--episodes 2] [--out bench/results_replay.json]

1. Fidelity (issue 14's figure): episodes of pick_cube collected by the scripted expert (ee_abs, the default
   controller, and joint) with the `sim` key, replayed in the same twin in actions mode (open loop) and states
   mode: whether every recorded sim state is reproduced bit for bit, the largest joint / tool / object error, and
   PSNR / SSIM of the mesh-mode frames against the recorded H.264 video (crf 20, yuv420p: the codec is lossy), next
   to the format floor (the twin's own frames after the 4:2:0 pixel-format conversion alone).
2. Speed: replay without rendering (--no-render: physics, controller, comparisons) against real time (the
   episode's duration at its recorded rate), and with rendering and frame metrics (PSNR, SSIM, replay.mp4), on this
   machine's CPU (Mesa llvmpipe for the mesh renderer).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before mujoco)


def collect_episodes(out: Path, controller: str, episodes: int, size: tuple[int, int] | None) -> Path:
    from dexvla.data.imagesize import ImageSize
    from dostwins.collect import CollectConfig, collect

    cfg = CollectConfig(task="pick_cube", controller=controller, episodes=episodes, seed=0,
                        image_size=ImageSize.from_wh(size) if size else None)
    rep = collect(cfg, out, progress=False)
    assert rep.succeeded == episodes, rep.failures
    return out


def replay_all(data: Path, out: Path, **opts: object) -> list[dict]:
    from dostwins.replay.episode import episode_files
    from dostwins.replay.options import ReplayOptions
    from dostwins.replay.write import replay_episode

    return [replay_episode(f, out / f.stem, ReplayOptions(html=False, **opts)) for f in episode_files(data)]


def fidelity(reports: list[dict]) -> dict:
    def worst(get: object) -> float:
        return max(get(r) for r in reports)  # type: ignore[operator]

    out = {"episodes": len(reports), "steps": [r["steps"] for r in reports],
           "bit_exact": all(r["sim"]["bit_exact"] for r in reports),
           "targets_exact": all(r["sim"]["targets_exact"] for r in reports),
           "joint_max_rad": worst(lambda r: r["motion"]["joints"]["max"]),
           "tool_max_mm": worst(lambda r: r["motion"]["ee"][0]["pos_mm"]["max"]),
           "object_max_mm": worst(lambda r: max(o["pos_mm"]["max"] for o in (r["objects"] or {}).values())),
           "success_as_recorded": all(r["success"]["replay"] == r["success"]["recorded"] for r in reports)}
    if reports[0]["visual"] is not None:
        cams = reports[0]["visual"]["cameras"]
        out["cameras"] = {c: {"psnr_mean": statistics.mean(r["visual"]["cameras"][c]["psnr"]["mean"] for r in reports),
                              "psnr_min": min(r["visual"]["cameras"][c]["psnr"]["min"] for r in reports),
                              "format_floor": statistics.mean(r["visual"]["cameras"][c]["format_floor_psnr"]
                                                              for r in reports),
                              "ssim_mean": statistics.mean(r["visual"]["cameras"][c]["ssim"]["mean"] for r in reports)}
                          for c in cams}
    return out


def speed(reports: list[dict]) -> dict:
    steps = sum(r["steps"] for r in reports)
    episode_s = sum(r["timing"]["episode_s"] for r in reports)
    wall = sum(r["timing"]["wall_s"] for r in reports)
    step_s = sum(r["timing"]["step_s"] for r in reports)
    return {"steps": steps, "episode_s": episode_s, "wall_s": wall, "x_real_time": episode_s / wall,
            "steps_per_s": steps / wall, "stepping_x_real_time": episode_s / step_s if step_s else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"),
                    help="every view's recorded size (default: 640 480)")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per controller (default: 2)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results_replay.json")
    args = ap.parse_args()
    res: dict = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                             "python": platform.python_version()},
                 "size": {"width": args.size[0], "height": args.size[1]}, "task": "pick_cube", "robot": "panda"}
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        tmp = Path(tmp)
        for controller in ("ee_abs", "joint"):
            t0 = time.perf_counter()
            data = collect_episodes(tmp / controller, controller, args.episodes, tuple(args.size))
            collect_s = time.perf_counter() - t0
            actions = replay_all(data, tmp / f"{controller}-actions", mode="actions")
            states = replay_all(data, tmp / f"{controller}-states", mode="states", video=False)
            motion = replay_all(data, tmp / f"{controller}-motion", mode="actions", render=False)
            res[controller] = {"collect_s": collect_s,
                               "actions_mode": fidelity(actions), "states_mode": fidelity(states),
                               "speed_no_render": speed(motion), "speed_rendered": speed(actions)}
            print(json.dumps({controller: res[controller]}, indent=1), flush=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
