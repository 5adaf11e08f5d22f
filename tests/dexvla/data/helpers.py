"""Builders and checks shared by the data-layer tests."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import av
import numpy as np

from dexvla.data.meta import VideoSettings
from dexvla.data.synthetic import write_synthetic


def make_dataset(root: Path, episodes: int = 3, length: int = 20, size: tuple[int, int] = (64, 80),
                 depth: bool = False, store_actions: bool = False, seed: int = 0,
                 video: VideoSettings | None = None) -> Path:
    """A small procedural dataset (2 views) written by the real writer."""
    return write_synthetic(root, episodes=episodes, length=length, seed=seed, size=size, depth=depth,
                           store_actions=store_actions, video=video, progress=False)


def tree_snapshot(root: Path) -> dict[str, tuple]:
    """Every file and symlink under root: (size, mtime_ns, sha256) -- to prove nothing changed."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_file():
                st = p.stat()
                out[rel] = (st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            else:
                out[rel] = ("dir",)
    return out


def decode_all(path: Path) -> list[np.ndarray]:
    """Every frame of a video as uint8 HxWx3, straight from PyAV."""
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def packet_bytes(path: Path) -> list[bytes]:
    """The bytes of every video packet, in file order."""
    with av.open(str(path)) as c:
        return [bytes(p) for p in c.demux(video=0) if p.size]


def make_dual_arm_dataset(root: Path, episodes: int = 2, length: int = 20, size: tuple[int, int] = (32, 32),
                          seed: int = 0) -> Path:
    """A small procedural two-arm dataset (14 dims: left/x .. left/gripper, right/x .. right/gripper, as a twin's
    ALOHA data names them), each arm one synthetic episode, written by the real writer."""
    from dexvla.data.meta import CameraSpec, DatasetMeta
    from dexvla.data.synthetic import STATE_NAMES, synthetic_episode
    from dexvla.data.writer import DexdataWriter

    names = [f"{arm}/{n}" for arm in ("left", "right") for n in STATE_NAMES]
    meta = DatasetMeta(fps=10.0, robot="two_grippers", cameras=[CameraSpec("top", *size), CameraSpec("wrist", *size)],
                       state_names=names, action_names=list(names), non_delta_dims=[6, 13])
    with DexdataWriter(root, meta) as w:
        for e in range(episodes):
            left = synthetic_episode(np.random.default_rng([seed, e, 0]), length, size)
            right = synthetic_episode(np.random.default_rng([seed, e, 1]), length, size)
            with w.episode(meta={"seed": [seed, e]}) as ep:
                for a, b in zip(left, right):
                    ep.add_frame(images={"top": a["images"]["cam_high"], "wrist": b["images"]["cam_wrist"]},
                                 state=np.r_[a["state"], b["state"]], prompt="hand the cube over")
    return root
