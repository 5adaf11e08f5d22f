"""The LeRobot half of bench/dexdata_loader.py; runs in the LeRobot venv (bench/lerobot_env.sh).

    python bench/lerobot_side.py write ROOT --episodes 20 --length 100 --size 224 224 --seed 0 [--vcodec h264]
    python bench/lerobot_side.py read ROOT --samples 1500 --workers 2 --batch 8 --horizon 16 --backend torchcodec

``write`` records the same procedural episodes as ``dexvla.data.synthetic`` (same seeds) with LeRobot's
own writer and defaults (``--vcodec`` picks another of its codecs, e.g. ``h264``); ``read`` times LeRobot's
loader (shuffled with replacement, action chunk of ``horizon`` steps via delta_timestamps) after a warm-up and
prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for dexvla.data.synthetic (numpy only)

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dexvla.data.synthetic import STATE_NAMES, synthetic_episode

CAMS = {"cam_high": "observation.images.cam_high", "cam_wrist": "observation.images.cam_wrist"}


def write(args: argparse.Namespace) -> None:
    root = Path(args.root)
    if root.exists():
        shutil.rmtree(root)
    h, w = args.size
    feats = {key: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
             for key in CAMS.values()}
    feats["observation.state"] = {"dtype": "float32", "shape": (7,), "names": STATE_NAMES}
    feats["action"] = {"dtype": "float32", "shape": (7,), "names": STATE_NAMES}
    t0 = time.perf_counter()
    ds = LeRobotDataset.create(repo_id="local/bench", root=root, fps=10, features=feats, use_videos=True,
                               vcodec=args.vcodec)
    for e in range(args.episodes):
        frames = list(synthetic_episode(np.random.default_rng([args.seed, e]), args.length, (h, w)))
        for t, fr in enumerate(frames):
            nxt = frames[min(t + 1, len(frames) - 1)]["state"]  # the next-state rule, stored explicitly
            ds.add_frame({CAMS["cam_high"]: fr["images"]["cam_high"], CAMS["cam_wrist"]: fr["images"]["cam_wrist"],
                          "observation.state": fr["state"], "action": nxt, "task": fr["prompt"]})
        ds.save_episode()
    ds.finalize()
    print(json.dumps({"write_s": time.perf_counter() - t0}))


def read(args: argparse.Namespace) -> None:
    fps = 10
    ds = LeRobotDataset("local/bench", root=args.root, video_backend=args.backend,
                        delta_timestamps={"action": [k / fps for k in range(args.horizon)]})
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=args.samples + 4 * args.batch,
                                             generator=torch.Generator().manual_seed(args.seed))
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch, sampler=sampler, num_workers=args.workers,
                                         persistent_workers=args.workers > 0,
                                         prefetch_factor=4 if args.workers else None)
    it = iter(loader)
    for _ in range(4):  # warm-up: worker start, decoder caches
        b = next(it)
    n, t0 = 0, time.perf_counter()
    for b in it:
        n += len(b["index"])
    dt = time.perf_counter() - t0
    shapes = {k: list(v.shape) for k, v in b.items() if hasattr(v, "shape")}
    print(json.dumps({"samples": n, "seconds": dt, "samples_per_s": n / dt, "backend": args.backend,
                      "shapes": shapes}))


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("root")
    w.add_argument("--episodes", type=int, default=20)
    w.add_argument("--length", type=int, default=100)
    w.add_argument("--size", type=int, nargs=2, default=[224, 224])
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--vcodec", default="libsvtav1", help="LeRobot's video codec (its default libsvtav1, or h264)")
    r = sub.add_parser("read")
    r.add_argument("root")
    r.add_argument("--samples", type=int, default=1500)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--batch", type=int, default=8)
    r.add_argument("--horizon", type=int, default=16)
    r.add_argument("--backend", default="torchcodec")
    r.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    (write if args.cmd == "write" else read)(args)


if __name__ == "__main__":
    main()
