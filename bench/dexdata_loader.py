"""Dexdata loader vs LeRobot's, on the same episodes: random-access samples/s and bytes on disk.

    .venv/bin/python bench/dexdata_loader.py                      # uses bench/lerobot_env.sh for the peer
    .venv/bin/python bench/dexdata_loader.py --lerobot-python none  # only the sequential-decode baseline

Both datasets hold the same procedural episodes (2 views, 224x224, 10 fps), written by each library's
own writer with its defaults (Dexdata: H.264 crf 20, keyframe every 8 frames, no B-frames, fastdecode;
LeRobot 0.4.4: AV1 crf 30, keyframe every 2 frames), and LeRobot once more with H.264 (``vcodec="h264"`` in
``LeRobotDataset.create``, its other settings its own), so that the ratio shows what is the format and what is
the code. A training sample is 2 images + the state + a
16-step action chunk, drawn uniformly at random with replacement, batch 8, 2 DataLoader workers;
rounds alternate between the two loaders and the median is reported. The baseline decodes the same
frames sequentially with plain PyAV, one decoding thread (as Dexdata's decoders use).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dexvla.data.info import disk_usage  # noqa: E402
from dexvla.data.reader import DexdataReader  # noqa: E402
from dexvla.data.synthetic import synthetic_episode, write_synthetic  # noqa: E402
from dexvla.data.torch_dataset import DexDataset, collate  # noqa: E402
from dexvla.data.transforms import Chunk, Pipeline  # noqa: E402


def dexdata_round(root: Path, samples: int, workers: int, batch: int, horizon: int, seed: int) -> float:
    ds = DexDataset(DexdataReader(root), Pipeline([Chunk(horizon)]))
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=samples + 4 * batch,
                                             generator=torch.Generator().manual_seed(seed))
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=sampler, num_workers=workers,
                                         collate_fn=collate, persistent_workers=workers > 0,
                                         prefetch_factor=4 if workers else None)
    it = iter(loader)
    for _ in range(4):
        next(it)
    n, t0 = 0, time.perf_counter()
    for b in it:
        n += len(b["prompt"])
    return n / (time.perf_counter() - t0)


def lerobot_round(py: str, root: Path, samples: int, workers: int, batch: int, horizon: int, seed: int,
                  backend: str) -> float:
    out = subprocess.run([py, str(REPO / "bench" / "lerobot_side.py"), "read", str(root), "--samples", str(samples),
                          "--workers", str(workers), "--batch", str(batch), "--horizon", str(horizon), "--seed",
                          str(seed), "--backend", backend], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["samples_per_s"]


def sequential_decode(root: Path, samples: int) -> float:
    """Plain PyAV, both views, frames in file order, through whole episodes: samples/s."""
    files = sorted((root / "video" / "cam_high").glob("*.mp4"))
    n, t0 = 0, time.perf_counter()
    for f in files:
        with av.open(str(f)) as a, av.open(str(root / "video" / "cam_wrist" / f.name)) as b:
            for c in (a, b):
                c.streams.video[0].codec_context.thread_count = 1
            for fa, fb in zip(a.decode(video=0), b.decode(video=0)):
                fa.to_ndarray(format="rgb24", threads=1)
                fb.to_ndarray(format="rgb24", threads=1)
                n += 1
                if n >= samples:
                    return n / (time.perf_counter() - t0)
    return n / (time.perf_counter() - t0)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255**2 / max(mse, 1e-12)))


def quality(dex: Path, lr: Path | None, episodes: int, length: int, size: tuple[int, int], seed: int) -> dict:
    """PSNR of each format's decoded cam_high frames against the generated frames (3 episodes)."""
    reader = DexdataReader(dex)
    out: dict[str, list[float]] = {"dexdata": [], "lerobot": []}
    lr_frames = None
    if lr is not None:
        with av.open(str(lr / "videos/observation.images.cam_high/chunk-000/file-000.mp4")) as c:
            lr_frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(3 * length), c.decode(video=0))]
    for e in range(min(3, episodes)):
        src = [f["images"]["cam_high"] for f in synthetic_episode(np.random.default_rng([seed, e]), length, size)]
        for t in range(0, length, 7):
            out["dexdata"].append(psnr(reader.images(e, t)["images_1"], src[t]))
            if lr_frames is not None:
                out["lerobot"].append(psnr(lr_frames[e * length + t], src[t]))
    return {k: float(np.mean(v)) for k, v in out.items() if v}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--length", type=int, default=100)
    p.add_argument("--size", type=int, nargs=2, default=[224, 224])
    p.add_argument("--samples", type=int, default=1500, help="timed samples per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lerobot-python", default=None,
                   help="python of a LeRobot 0.4.4 venv (default: set one up with bench/lerobot_env.sh; 'none' skips)")
    p.add_argument("--lerobot-backend", default="torchcodec", help="LeRobot video backend (torchcodec | pyav)")
    p.add_argument("--lerobot-vcodec", nargs="+", default=["libsvtav1", "h264"],
                   help="LeRobot datasets to write and read, one per codec (default: its AV1 default and H.264)")
    p.add_argument("--work", type=Path, default=REPO / ".bench" / "loader")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args()
    size = tuple(args.size)
    py = args.lerobot_python
    if py is None:
        py = subprocess.run([str(REPO / "bench" / "lerobot_env.sh")], capture_output=True, text=True,
                            check=True).stdout.strip().splitlines()[-1]
    if py == "none":
        py = None
    work = args.work
    dex = work / "dexdata"
    lrs = {c: work / f"lerobot_{c}" for c in args.lerobot_vcodec}
    marker = work / ".dexdata-bench"
    if work.exists():
        if any(work.iterdir()) and not marker.exists():
            sys.exit(f"{work} exists and was not made by this benchmark; choose another --work")
        shutil.rmtree(work)
    work.mkdir(parents=True)
    marker.touch()

    t0 = time.perf_counter()
    write_synthetic(dex, episodes=args.episodes, length=args.length, seed=args.seed, size=size, progress=False)
    print(f"dexdata: wrote {args.episodes} x {args.length} frames in {time.perf_counter() - t0:.1f} s")
    if py:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        reader = DexdataReader(dex)
        ours = np.concatenate([reader.table(e).state for e in range(reader.num_episodes)])
        for codec, lr in lrs.items():
            res = subprocess.run([py, str(REPO / "bench" / "lerobot_side.py"), "write", str(lr), "--episodes",
                                  str(args.episodes), "--length", str(args.length), "--size", *map(str, size),
                                  "--seed", str(args.seed), "--vcodec", codec], capture_output=True, text=True, env=env)
            if res.returncode:
                sys.exit(f"LeRobot writer ({codec}) failed:\n{res.stderr[-3000:]}")
            print(f"lerobot ({codec}): wrote the same episodes in "
                  f"{json.loads(res.stdout.splitlines()[-1])['write_s']:.1f} s")
            # the two datasets must hold the same episodes
            lr_state = np.stack(pq.read_table(lr / "data/chunk-000/file-000.parquet")
                                .column("observation.state").to_numpy(zero_copy_only=False))
            assert np.array_equal(lr_state.astype(np.float32), ours), "the datasets differ"
            shutil.rmtree(lr / "images", ignore_errors=True)  # LeRobot's empty scratch folders

    ours_sps: list[float] = []
    peer_sps: dict[str, list[float]] = {c: [] for c in lrs}
    for r in range(args.rounds):
        ours_sps.append(dexdata_round(dex, args.samples, args.workers, args.batch, args.horizon, args.seed + r))
        line = f"round {r + 1}: dexdata {ours_sps[-1]:.0f} samples/s"
        for codec, lr in lrs.items() if py else ():
            peer_sps[codec].append(lerobot_round(py, lr, args.samples, args.workers, args.batch, args.horizon,
                                                 args.seed + r, args.lerobot_backend))
            line += f", lerobot {codec} {peer_sps[codec][-1]:.0f}"
        print(line)
    seq = sequential_decode(dex, args.samples)
    dex_bytes = sum(disk_usage(dex).values())

    ours_med = statistics.median(ours_sps)
    print()
    print(f"frames: {args.episodes * args.length}, 2 views {size[0]}x{size[1]}, chunk {args.horizon}, "
          f"{args.workers} workers, batch {args.batch}, cpu threads {torch.get_num_threads()}")
    print(f"dexdata random access        {ours_med:8.0f} samples/s")
    print(f"plain PyAV sequential decode {seq:8.0f} samples/s   ratio dexdata/sequential = {ours_med / seq:.2f}")
    print(f"bytes on disk: dexdata {dex_bytes / 1e6:.2f} MB")
    q_dex = quality(dex, None, args.episodes, args.length, size, args.seed)["dexdata"]
    print(f"PSNR vs source frames (dB): dexdata {q_dex:.1f}")
    result: dict = {"dexdata": {"samples_per_s": ours_sps, "bytes": dex_bytes, "psnr_db": q_dex},
                    "sequential_samples_per_s": seq, "lerobot": {}, "args": vars(args) | {"work": str(work)}}
    for codec, lr in lrs.items() if py else ():
        peer_med = statistics.median(peer_sps[codec])
        lr_bytes = sum(f.stat().st_size for f in lr.rglob("*") if f.is_file())
        q = quality(dex, lr, args.episodes, args.length, size, args.seed)["lerobot"]
        print(f"lerobot {codec} ({args.lerobot_backend}) random access {peer_med:8.0f} samples/s   "
              f"ratio dexdata/lerobot = {ours_med / peer_med:.2f}; {lr_bytes / 1e6:.2f} MB (dexdata/lerobot = "
              f"{dex_bytes / lr_bytes:.2f}); PSNR {q:.1f} dB")
        result["lerobot"][codec] = {"samples_per_s": peer_sps[codec], "bytes": lr_bytes, "psnr_db": q,
                                    "ratio": ours_med / peer_med}
    if args.out:
        args.out.write_text(json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
