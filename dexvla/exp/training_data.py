"""A training run's data: the Exp's datasets (``data.dataset_path``, or several in ``data.datasets``), each with its
own norm stats, arm layout and pipeline, and the one dataset + sampler the loader reads them through.

Rank 0 writes each dataset's stats into the output folder (:meth:`TrainingData.write_stats`: ``norm_stats.json``
for the first, ``norm_stats.<name>.json`` for the others, the names checkpoints copy them under); every rank then
reads them back (:meth:`TrainingData.load`). Several datasets are concatenated (``ConcatDataset``, in
``data.datasets`` order) and drawn by weight (:class:`~dexvla.data.mixture.WeightedSampler`, what
``BaseExp.build_sampler`` gives for a :class:`~dexvla.data.mixture.DatasetMix`); each sample goes through its own
dataset's pipeline, so its normalization, its dims' slots and its loss mask are its dataset's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..data.errors import DexdataError
from ..data.mixture import DatasetMix, WeightedSampler
from ..data.stats import NormStats
from ..policies.base import VLAPolicy
from ..policies.processor import Processor
from ..policies.types import DatasetInfo

if TYPE_CHECKING:  # the Exp's type only (it imports this module's importer); readers need PyAV
    from ..data.reader import DexdataReader
    from .base import BaseExp

log = logging.getLogger("dexvla.train")


@dataclass
class TrainingData:
    """The run's datasets in order: their readers, names, weights and stats files; after :meth:`load` their stats
    and what checkpoints record of them (``infos``)."""

    readers: list[DexdataReader]
    names: list[str]
    weights: list[float]
    files: list[str]
    stats: list[NormStats] = field(default_factory=list)
    infos: list[DatasetInfo] = field(default_factory=list)

    @classmethod
    def open(cls, exp: BaseExp) -> TrainingData:
        """Open every dataset of ``exp`` (``action.mode`` auto settled: :meth:`BaseExp.open_datasets`)."""
        entries = exp.data.entries()
        readers = exp.open_datasets()
        return cls(readers, [e.name for e in entries], [e.weight for e in entries], exp.stats_files())

    @property
    def several(self) -> bool:
        return len(self.readers) > 1

    @property
    def source(self) -> DexdataReader | DatasetMix:
        """What ``BaseExp.build_sampler`` draws from: the one reader, or the mix of several."""
        return DatasetMix(self.readers, self.weights, self.names) if self.several else self.readers[0]

    @property
    def frames(self) -> int:
        return sum(len(r) for r in self.readers)

    def write_stats(self, exp: BaseExp, out: Path) -> None:
        """Rank 0: each dataset's stats (:meth:`BaseExp.norm_stats`) into ``out``, under its stats file."""
        out.mkdir(parents=True, exist_ok=True)
        for i, (reader, name) in enumerate(zip(self.readers, self.files)):
            exp.norm_stats(reader, i).save(out / name)

    def load(self, exp: BaseExp, out: Path) -> None:
        """Every rank: the stats rank 0 wrote, and each dataset's info (its arm layout; its prompts when there are
        several). Datasets that would give the model different numbers of views are refused (DexdataError)."""
        self.stats = [NormStats.load(out / name) for name in self.files]
        self.infos = [exp.dataset_info(r, i, several=self.several) for i, r in enumerate(self.readers)]
        first = self.infos[0]
        for i, info in enumerate(self.infos[1:], start=1):
            if len(info.cameras) != len(first.cameras):
                cams = ", ".join(c.name for c in self.readers[i].meta.cameras)
                raise DexdataError(f"data.datasets[{i}] ({self.readers[i].root})",
                                   f"gives the model {len(info.cameras)} views ({', '.join(info.cameras)}), "
                                   f"data.datasets[0] {len(first.cameras)} ({', '.join(first.cameras)}): set "
                                   f"data.datasets[{i}].image_keys to {len(first.cameras)} of its cameras ({cams})")

    def checkpoint_stats(self, out: Path) -> dict[str, Path]:
        """The further datasets' stats files a checkpoint copies (the first's is its norm_stats.json)."""
        return {name: out / name for name in self.files[1:]}

    def close(self) -> None:
        for r in self.readers:
            r.close()


def build_training_set(exp: BaseExp, data: TrainingData, tokenizer: Any, policy: VLAPolicy,
                       info: Any) -> tuple[torch.utils.data.Dataset, torch.utils.data.Sampler, Processor]:
    """(dataset, sampler, the processor whose collate batches it): each dataset through its own pipeline and
    processor (``BaseExp.build_pipeline`` / ``build_processor`` / ``build_dataset``), several concatenated in order,
    the sampler ``BaseExp.build_sampler``'s over :attr:`TrainingData.source`."""
    sets, processors = [], []
    for reader, stats, dinfo in zip(data.readers, data.stats, data.infos):
        processor = exp.build_processor(tokenizer, policy, list(dinfo.cameras.values()))
        sets.append(exp.build_dataset(reader, exp.build_pipeline(stats, dinfo), processor, dinfo))
        processors.append(processor)
    dataset = sets[0] if len(sets) == 1 else torch.utils.data.ConcatDataset(sets)
    sampler = exp.build_sampler(data.source, info)
    if data.several and not isinstance(sampler, WeightedSampler) and len(set(data.weights)) > 1:
        log.warning("%s.build_sampler gives a %s: the weights of data.datasets are not applied (its draws follow "
                    "the datasets' sizes)", type(exp).__name__, type(sampler).__name__)
    return dataset, sampler, processors[0]
