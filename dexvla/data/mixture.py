"""Several datasets in one training run: one index space over them, and the sampler that draws by weight.

    mix = DatasetMix(readers, weights=[3.0, 1.0], names=["pick_cube", "aloha_handover"])
    data = torch.utils.data.ConcatDataset([DexDataset(r, pipeline_of(r)) for r in readers])
    sampler = WeightedSampler(mix.sizes, mix.weights, seed=0)

Index ``i`` of the mix is frame ``i - offsets[k]`` of dataset ``k`` (the datasets one after the other, as
``ConcatDataset`` numbers them). :class:`WeightedSampler` makes each epoch a sequence of ``sum(sizes)`` draws (or
``num_samples``): every draw picks dataset ``k`` with probability ``weights[k] / sum(weights)``, then that
dataset's next frame in a shuffled pass over its frames (a new pass once it is used up), so a dataset's frames
repeat only after all of them came. The sequence depends on (seed, epoch) alone: the same on every process, which
takes every ``world_size``-th draw from its ``rank`` on, and the same with 0 or N DataLoader workers (the sampler
runs in the loading process).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Iterator, Sequence

import numpy as np
import torch

from .errors import DexdataError
from .index import EpisodeRef

if TYPE_CHECKING:  # only its type: the mix is handed readers (PyAV), importing this module loads none
    from .reader import DexdataReader


class DatasetMix:
    """Readers of several datasets as one index space, each with its weight and name. ``episodes`` lists every
    dataset's episodes in that order (samplers that group frames by episode read it as they read one reader's)."""

    def __init__(self, readers: Sequence[DexdataReader], weights: Sequence[float], names: Sequence[str]):
        if not readers or not len(readers) == len(weights) == len(names):
            raise ValueError(f"a mix needs as many weights and names as readers, got {len(readers)} readers, "
                             f"{len(weights)} weights, {len(names)} names")
        self.readers = list(readers)
        self.weights = [float(w) for w in weights]
        self.names = list(names)
        self.sizes = [len(r) for r in self.readers]
        for r, n in zip(self.readers, self.sizes):
            if n == 0:
                raise DexdataError(r.root, "holds no frames (an empty dataset cannot be drawn from)")
        self.offsets = np.cumsum([0] + self.sizes[:-1]).tolist()
        self.episodes: list[EpisodeRef] = [e for r in self.readers for e in r.episodes]

    def __len__(self) -> int:
        return sum(self.sizes)

    def locate(self, index: int) -> tuple[int, int]:
        """Mix index -> (dataset, frame index within that dataset)."""
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range ({len(self)} frames)")
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return k, index - self.offsets[k]

    def close(self) -> None:
        for r in self.readers:
            r.close()


class WeightedSampler(torch.utils.data.Sampler[int]):
    """Mix indices drawn by dataset weight (see the module's doc); ``set_epoch`` picks the epoch's draws. Every rank
    gets ``num_samples // world_size`` of them."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], seed: int = 0, rank: int = 0,
                 world_size: int = 1, num_samples: int | None = None):
        if not sizes or len(sizes) != len(weights):
            raise ValueError(f"one weight per dataset: {len(sizes)} sizes, {len(weights)} weights")
        if any(n < 1 for n in sizes):
            raise ValueError(f"every dataset needs a frame, sizes {list(sizes)}")
        if any(not w > 0 for w in weights):
            raise ValueError(f"weights must be > 0, got {list(weights)}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} of {world_size} processes")
        self.sizes = [int(n) for n in sizes]
        self.probs = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
        self.offsets = np.cumsum([0] + self.sizes[:-1])
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.num_samples = sum(self.sizes) if num_samples is None else int(num_samples)
        if self.num_samples < world_size:
            raise ValueError(f"{self.num_samples} draws per epoch cannot feed {world_size} processes")
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def draws(self) -> np.ndarray:
        """Every process's draws of the current epoch, in order (mix indices)."""
        rng = np.random.default_rng([self.seed, self.epoch])
        which = rng.choice(len(self.sizes), size=self.num_samples, p=self.probs)
        out = np.empty(self.num_samples, dtype=np.int64)
        for k, n in enumerate(self.sizes):
            slots = np.flatnonzero(which == k)
            passes = -(-len(slots) // n)  # shuffled passes over the dataset's frames, as many as its draws need
            frames = np.concatenate([rng.permutation(n) for _ in range(passes)]) if passes else np.empty(0, np.int64)
            out[slots] = self.offsets[k] + frames[:len(slots)]
        return out

    def __iter__(self) -> Iterator[int]:
        per_rank = len(self)
        return iter(self.draws()[self.rank::self.world_size][:per_rank].tolist())

    def __len__(self) -> int:
        return self.num_samples // self.world_size
