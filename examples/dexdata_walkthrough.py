"""Record a small Dexdata dataset, check it, compute norm stats and train-load it: the data layer in one file.

    python examples/dexdata_walkthrough.py [OUT_DIR]

Copy the recording loop for your own robot: replace ``rollout()`` with your camera frames and joint
states. Everything else (stats, pipeline, loader, inverse at inference) stays as it is.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Iterator

import numpy as np

from dexvla.data import CameraSpec, DatasetMeta, DexdataReader, DexdataWriter
from dexvla.data.stats import compute_norm_stats
from dexvla.data.synthetic import synthetic_episode
from dexvla.data.torch_dataset import DexDataset, make_loader
from dexvla.data.transforms import Chunk, DeltaActions, Normalize, PadDims, Pipeline
from dexvla.data.validate import validate


def rollout(seed: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """Stand-in for a robot: yields (top RGB, wrist RGB, 7-D state, prompt) per control step."""
    for frame in synthetic_episode(np.random.default_rng(seed), length=40, size=(96, 96)):
        yield frame["images"]["cam_high"], frame["images"]["cam_wrist"], frame["state"], frame["prompt"]


def main(out: Path) -> None:
    # 1. record: one mp4 per camera per episode, one jsonl line per frame; each episode lands atomically
    meta = DatasetMeta(fps=10, robot="my_arm", cameras=[CameraSpec("top", 96, 96), CameraSpec("wrist", 96, 96)],
                       state_names=["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
                       non_delta_dims=[6], periodic_dims=[5])
    with DexdataWriter(out, meta) as writer:
        for seed in range(4):
            with writer.episode(meta={"seed": seed}) as ep:
                for top, wrist, state, prompt in rollout(seed):
                    ep.add_frame(images={"top": top, "wrist": wrist}, state=state, prompt=prompt)

    # 2. check every line and every video
    report = validate(out, progress=False)
    print(f"validate: {'OK' if report.ok else report.problems}, {report.frames} frames")

    # 3. norm stats of delta actions over 16-step chunks (what `dexvla data stats` writes)
    reader = DexdataReader(out)
    stats = compute_norm_stats(reader, action_mode="delta", horizon=16, progress=False)
    stats.save(out / "norm_stats.json")

    # 4. one transform pipeline for training and inference
    pipe = Pipeline([Chunk(16), DeltaActions("delta", meta.non_delta_dims, meta.periodic_dims),
                     Normalize(stats.stats, "quantile"), PadDims(16)])
    loader = make_loader(DexDataset(reader, pipe), batch_size=8, num_workers=2)
    batch = next(iter(loader))
    print("batch:", {k: tuple(v.shape) for k, v in batch["images"].items()}, "actions", tuple(batch["actions"].shape))

    # 5. at inference: a model's (normalized, padded, delta) chunk back to absolute robot actions
    ep, t = int(batch["episode"][0]), int(batch["frame"][0])
    chunk = pipe.inverse({"actions": batch["actions"][0].numpy(), "state": reader.table(ep).state[t],
                          "action_dim_mask": batch["action_dim_mask"][0].numpy()})["actions"]
    print("absolute chunk:", chunk.shape, "first step", np.round(chunk[0], 3).tolist())


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out/walkthrough"))
