"""Random access to the frames of a Dexdata dataset.

    reader = DexdataReader("data/pick")
    ep, t = reader.locate(1234)                  # global sample index -> (episode, frame)
    s = reader.sample(ep, t, horizon=16)         # images, state, up to 16 future actions, prompt

The episode list comes from ``index_cache.json`` (rebuilt when stale). Each episode's jsonl is parsed
once per process, on first use, into arrays (:class:`EpisodeTable`) that later samples slice; video
decoders stay open across samples in a :class:`DecoderCache`, and only the frames a sample needs are
decoded. A reader can be pickled to DataLoader workers: they receive the index and open their own
decoders.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import av
import numpy as np

from .episode import EpisodeTable, MediaColumn, load_episode
from .errors import DexdataError
from .imagesize import ImageSize
from .index import EpisodeRef, list_jsonl, load_index
from .meta import CameraSpec, DatasetMeta, read_meta
from .paths import VIDEO_DIR
from .video import DecoderCache, probe, read_image

log = logging.getLogger("dexvla.data")


PROMPT_EPISODES = 200  # episodes read for a dataset's prompts (DexdataReader.prompts)
ASSUMED_FPS = 30.0  # the frame rate of a dataset without meta.json (durations only: training does not use it)


def infer_meta(root: Path) -> DatasetMeta:
    """Metadata derived from the data, for datasets without meta.json (fps unknown: 30 assumed)."""
    files = list_jsonl(root)
    if not files:
        raise DexdataError(root, "no episodes under jsonl/ and no meta.json")
    table = load_episode(root, Path(root) / "jsonl" / files[0], files[0][: -len(".jsonl")])
    cams = []
    for key in sorted(k for k in table.media if k.startswith("images_")):
        col = table.media[key]
        h = w = 0
        if col.kind == "video":
            path = Path(root) / VIDEO_DIR / col.urls[0]
            try:
                info = probe(path)
            except (av.error.FFmpegError, OSError, ValueError) as e:
                raise DexdataError(path, f"cannot read it to infer the camera size (no meta.json): {e}") from None
            h, w = info["height"], info["width"]
        cams.append(CameraSpec(name=key, height=max(h, 1), width=max(w, 1), key=key,
                               depth=key.replace("images_", "depths_", 1) in table.media))
    return DatasetMeta(fps=ASSUMED_FPS, cameras=cams, state_dim=table.state.shape[1], action_dim=table.action.shape[1],
                       inferred=True)


class DexdataReader:
    def __init__(self, root: str | Path, write_cache: bool = True, max_open_videos: int = 64):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DexdataError(self.root, "no such dataset folder")
        meta = read_meta(self.root)
        self.episodes: list[EpisodeRef] = load_index(self.root, meta.to_json() if meta else None, write=write_cache)
        if meta is None:
            meta = infer_meta(self.root)
            log.warning("%s: no meta.json: cameras and dims inferred from the first episode; fps, state/action "
                        "names and non-delta dims unknown (fps %g assumed; `dexvla data init` writes a meta.json)",
                        self.root, meta.fps)
        self.meta: DatasetMeta = meta
        self._starts = np.cumsum([0] + [e.frames for e in self.episodes], dtype=np.int64)
        self._by_name = {e.name: i for i, e in enumerate(self.episodes)}
        self._tables: dict[int, EpisodeTable] = {}
        self.decoders = DecoderCache(max_open_videos)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_tables"] = {}  # workers parse what they touch; the index travels
        return state

    # ---- index ----
    def __len__(self) -> int:
        return int(self._starts[-1])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def episode_index(self, name: str) -> int:
        try:
            return self._by_name[name]
        except KeyError:
            raise DexdataError(self.root, f"no episode {name!r}") from None

    def locate(self, index: int) -> tuple[int, int]:
        """Global frame index -> (episode index, frame index within it)."""
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range ({len(self)} frames)")
        ep = int(np.searchsorted(self._starts, index, side="right") - 1)
        return ep, int(index - self._starts[ep])

    def table(self, ep: int) -> EpisodeTable:
        """Episode ``ep`` parsed into arrays (once per process)."""
        t = self._tables.get(ep)
        if t is None:
            ref = self.episodes[ep]
            t = load_episode(self.root, ref.jsonl, ref.name)
            if len(t) != ref.frames:
                raise DexdataError(ref.jsonl, f"has {len(t)} frames, the index says {ref.frames}: delete "
                                              f"jsonl/index_cache.json or reopen the dataset")
            self._tables[ep] = t  # a dict store is atomic; two threads parsing at once store equal tables
        return t

    def prompts(self, max_episodes: int = PROMPT_EPISODES) -> list[str]:
        """The distinct prompts of the first ``max_episodes`` episodes, sorted (what the tiny tokenizer is trained on
        and a checkpoint of several datasets tells them apart by)."""
        found: set[str] = set()
        for ep in range(min(self.num_episodes, max_episodes)):
            found.update(self.table(ep).prompts)
        return sorted(found)

    # ---- media ----
    def _media(self, table: EpisodeTable, key: str, frames: list[int], size: ImageSize | None
               ) -> list[np.ndarray]:
        col: MediaColumn | None = table.media.get(key)
        if col is None:
            raise DexdataError(table.path, f"episode has no {key!r}; it has {sorted(table.media)}")
        out: list[np.ndarray | None] = [None] * len(frames)
        by_url: dict[int, list[int]] = {}
        for i, t in enumerate(frames):
            by_url.setdefault(int(col.url_index[t]), []).append(i)
        for u, slots in by_url.items():
            path = self.root / VIDEO_DIR / col.urls[u]
            try:
                if col.kind == "video":
                    imgs = self.decoders.frames(path, [int(col.frame_idx[frames[i]]) for i in slots], size)
                else:
                    imgs = [read_image(path, size)] * len(slots)
            except FileNotFoundError:
                raise DexdataError(path, f"missing (referenced by {table.path.name} as {key})") from None
            except IndexError as e:
                raise DexdataError(table.path, f"{key}: {e}") from None
            except (av.error.FFmpegError, ValueError, OSError) as e:
                raise DexdataError(path, f"cannot decode: {e}") from None
            for i, img in zip(slots, imgs):
                out[i] = img
        return out  # type: ignore[return-value]

    def images(self, ep: int, t: int, keys: list[str] | None = None, size: ImageSize | None = None
               ) -> dict[str, np.ndarray]:
        """RGB views of frame ``t`` as uint8 HxWx3, by jsonl key (``images_1``...); resized to ``size`` (ImageSize)."""
        table = self.table(ep)
        keys = keys if keys is not None else [c.key for c in self.meta.cameras]
        return {k: self._media(table, k, [t], size)[0] for k in keys}

    def depths(self, ep: int, t: int, keys: list[str] | None = None, size: ImageSize | None = None
               ) -> dict[str, np.ndarray]:
        """Depth views of frame ``t`` as float32 HxW metres (0 = no reading), by ``depths_N`` key."""
        table = self.table(ep)
        cams = [c for c in self.meta.cameras if c.depth]
        if keys is not None:
            cams = [c for c in cams if c.depth_key in keys]
        return {c.depth_key: self._media(table, c.depth_key, [t], size)[0].astype(np.float32) / c.depth_scale
                for c in cams}

    def frames(self, ep: int, key: str, ts: list[int], size: ImageSize | None = None) -> list[np.ndarray]:
        """One view at several frames (decoded in order: one pass per group of pictures)."""
        return self._media(self.table(ep), key, ts, size)

    # ---- samples ----
    def sample(self, ep: int, t: int, horizon: int = 1, image_keys: list[str] | None = None,
               image_size: ImageSize | None = None, depth: bool = False) -> dict[str, Any]:
        """One training sample before transforms.

        ``actions`` holds the stored or derived actions of frames t .. t+horizon-1 that exist (fewer near
        the episode's end; :class:`dexvla.data.transforms.Chunk` pads them)."""
        table = self.table(ep)
        if not 0 <= t < len(table):
            raise IndexError(f"frame {t} out of range (episode has {len(table)})")
        sample = {
            "images": self.images(ep, t, image_keys, image_size),
            "state": table.state[t],
            "actions": table.action[t: t + horizon],
            "prompt": table.prompts[t],
            "episode": ep,
            "frame": t,
        }
        if depth:
            sample["depths"] = self.depths(ep, t, size=image_size)
        return sample

    def close(self) -> None:
        self.decoders.close()


__all__ = ["DexdataReader", "infer_meta"]
