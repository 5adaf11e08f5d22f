"""torch Dataset and collate over a Dexdata dataset, for training.

    pipeline = Pipeline([Chunk(16), DeltaActions("delta", meta.non_delta_dims), Normalize(stats.stats)])
    ds = DexDataset("data/pick", pipeline, image_size=(224, 224))
    loader = make_loader(ds, batch_size=32, num_workers=4)

Images stay uint8 (HxWx3) from decode to batch, so workers send a quarter of the bytes float32 would
take; convert to float on the training device. The dataset pickles only the index to workers (each
worker opens its own decoders and parses the episodes it touches, once).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from .imagesize import ImageSize
from .reader import DexdataReader
from .transforms import TENSOR_KEYS, Pipeline


class DexDataset(Dataset):
    def __init__(self, source: str | Path | DexdataReader, pipeline: Pipeline | None = None,
                 image_keys: Sequence[str] | None = None, image_size: ImageSize | None = None,
                 depth: bool = False):
        self.reader = source if isinstance(source, DexdataReader) else DexdataReader(source)
        self.pipeline = pipeline if pipeline is not None else Pipeline([])
        self.image_keys = list(image_keys) if image_keys is not None else [c.key for c in self.reader.meta.cameras]
        self.image_size = ImageSize(*image_size) if image_size is not None else None
        self.depth = depth

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, index: int) -> dict[str, Any]:
        ep, t = self.reader.locate(int(index))
        sample = self.reader.sample(ep, t, horizon=self.pipeline.horizon, image_keys=self.image_keys,
                                    image_size=self.image_size, depth=self.depth)
        sample = self.pipeline(sample)
        return to_tensors(sample)


def to_tensors(sample: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, val in sample.items():
        if key in ("images", "depths"):
            out[key] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in val.items()}
        elif key in TENSOR_KEYS:
            out[key] = torch.from_numpy(np.ascontiguousarray(val))
        elif key in ("episode", "frame"):
            out[key] = torch.tensor(val, dtype=torch.int64)
        else:
            out[key] = val
    return out


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors (images per view: uint8[B, H, W, 3]); other values become lists."""
    first = samples[0]
    out: dict[str, Any] = {}
    for key, val in first.items():
        if isinstance(val, dict):
            out[key] = {k: torch.stack([s[key][k] for s in samples]) for k in val}
        elif isinstance(val, torch.Tensor):
            out[key] = torch.stack([s[key] for s in samples])
        else:
            out[key] = [s[key] for s in samples]
    return out


def make_loader(dataset: Dataset, batch_size: int, num_workers: int = 2, shuffle: bool = True, seed: int = 0,
                drop_last: bool = True, prefetch_factor: int = 4, sampler: Sampler | None = None,
                collate_fn: Callable[[list[dict[str, Any]]], dict[str, Any]] = collate,
                spawn: bool = False) -> DataLoader:
    """The one DataLoader recipe (training's ``BaseExp.build_loader`` uses it too): persistent workers with
    prefetching, so decoding keeps up; ``sampler`` (training's sharded, resumable one) replaces ``shuffle``;
    ``spawn``: fresh worker processes (no inherited CUDA or FFmpeg state)."""
    g = torch.Generator()
    g.manual_seed(seed)
    kw: dict[str, Any] = {}
    if num_workers > 0:
        kw = {"persistent_workers": True, "prefetch_factor": prefetch_factor}
        if spawn:
            kw["multiprocessing_context"] = "spawn"
    order: dict[str, Any] = {"sampler": sampler} if sampler is not None else {"shuffle": shuffle}
    return DataLoader(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate_fn,
                      drop_last=drop_last, generator=g, **order, **kw)
