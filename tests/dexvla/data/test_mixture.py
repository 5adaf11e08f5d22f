"""Several datasets in one run: the config that lists them, one index space over them, draws by weight."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.config import DataConfig
from dexvla.data.mixture import DatasetMix, WeightedSampler
from dexvla.data.reader import DexdataReader
from dexvla.data.torch_dataset import DexDataset, make_loader
from dexvla.data.transforms import Chunk, PadDims, Pipeline
from dexvla.fields import apply_override

from .helpers import make_dataset, make_dual_arm_dataset


@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory):
    """A single-arm (7 dims, 3 x 12 frames) and a dual-arm dataset (14 dims, 2 x 10 frames)."""
    root = tmp_path_factory.mktemp("mix")
    return (make_dataset(root / "single", episodes=3, length=12, size=(32, 32)),
            make_dual_arm_dataset(root / "dual", episodes=2, length=10))


# ------------------------------------------------------------------ data.datasets
def test_datasets_are_listed_with_weights_and_names():
    cfg = DataConfig(datasets=[{"path": "a/pick_cube", "weight": 3}, {"path": "b/pick_cube"},
                               {"path": "c/aloha", "name": "bimanual", "pad_index": [0, 1]}])
    entries = cfg.entries()
    assert [e.name for e in entries] == ["pick_cube", "pick_cube-2", "bimanual"]
    assert [e.weight for e in entries] == [3.0, 1.0, 1.0] and entries[2].pad_index == (0, 1)
    assert [e.name for e in DataConfig(dataset_path="data/pick_cube/").entries()] == ["pick_cube"]
    assert DataConfig().entries() == []


@pytest.mark.parametrize("value, message", [
    ('[{"path": "a"}, {"path": "b", "weight": -1}]', r"data\.datasets\[1\]\.weight must be > 0, got -1$"),
    ('[{"path": "a", "weight": 0}]', r"data\.datasets\[0\]\.weight must be > 0, got 0$"),
    ('[{"path": "a", "weight": "x"}]', r"data\.datasets\[0\]\.weight must be a number, got 'x'"),
    ('[{"path": ""}]', r"data\.datasets\[0\]\.path must be a Dexdata folder, got ''"),
    ('[{"path": "a", "wieght": 2}]', r"data\.datasets\[0\]\.wieght: unknown key \(known: path, weight,"),
    ('[{"path": "a", "pad_index": [0, 0]}]', r"data\.datasets\[0\]\.pad_index must hold distinct slots >= 0"),
    ('[{"path": "a", "name": "../x"}]', r"data\.datasets\[0\]\.name must be letters"),
    ('[{"path": "a", "name": "x"}, {"path": "b", "name": "x"}]', r"two datasets are named 'x'"),
    ('["a"]', r"expected an object, got 'a'"),
])
def test_bad_entries_are_refused_naming_the_field(value, message):
    with pytest.raises(ValueError, match=message):
        apply_override(DataConfig(), f"datasets={value}")


def test_dataset_path_and_datasets_are_one_or_the_other():
    with pytest.raises(ValueError, match=r"data\.dataset_path and data\.datasets are both set: give one"):
        DataConfig(dataset_path="a", datasets=[{"path": "b"}])
    cfg = DataConfig(dataset_path="a")
    apply_override(cfg, "dataset_path=")  # what the error tells: clear the one-dataset form, then list several
    apply_override(cfg, 'datasets=[{"path": "b"}, {"path": "c"}]')
    assert [e.path for e in cfg.entries()] == ["b", "c"]


# ------------------------------------------------------------------ the sampler
def test_draws_follow_the_weights_and_every_frame_comes_before_any_repeats():
    sizes, weights = [50, 200, 30], [3.0, 1.0, 1.0]
    sampler = WeightedSampler(sizes, weights, seed=0, num_samples=50_000)
    draws = np.asarray(list(sampler))
    which = np.searchsorted(np.cumsum(sizes), draws, side="right")
    share = np.bincount(which, minlength=3) / len(draws)
    expected = np.asarray(weights) / sum(weights)
    sigma = np.sqrt(expected * (1 - expected) / len(draws))
    assert np.all(np.abs(share - expected) < 5 * sigma), (share, expected)  # 5 sigma: fails ~1 in 10^6 draws
    for k, (lo, n) in enumerate(zip([0, 50, 250], sizes)):  # shuffled passes: each frame drawn equally often (+-1)
        counts = np.bincount(draws[which == k] - lo, minlength=n)
        assert counts.max() - counts.min() <= 1, (k, counts.min(), counts.max())


def test_draws_are_deterministic_per_seed_and_epoch_and_split_over_ranks():
    def draws(seed=0, epoch=0, rank=0, world=1):
        s = WeightedSampler([20, 30], [1.0, 2.0], seed=seed, rank=rank, world_size=world)
        s.set_epoch(epoch)
        return list(s)

    assert draws() == draws() and len(draws()) == 50
    assert draws() != draws(epoch=1) and draws() != draws(seed=1)
    r0, r1 = draws(rank=0, world=2), draws(rank=1, world=2)
    assert len(r0) == len(r1) == 25
    assert [x for pair in zip(r0, r1) for x in pair] == draws()  # the ranks take turns through one sequence
    with pytest.raises(ValueError, match=r"weights must be > 0, got \[1.0, 0.0\]"):
        WeightedSampler([2, 2], [1.0, 0.0])


def test_a_mix_numbers_its_datasets_one_after_the_other(two_datasets):
    readers = [DexdataReader(p) for p in two_datasets]
    mix = DatasetMix(readers, [1.0, 1.0], ["single", "dual"])
    assert len(mix) == 36 + 20 and mix.sizes == [36, 20] and mix.offsets == [0, 36]
    assert mix.locate(35) == (0, 35) and mix.locate(36) == (1, 0) and mix.locate(55) == (1, 19)
    assert [e.frames for e in mix.episodes] == [12, 12, 12, 10, 10]
    with pytest.raises(IndexError):
        mix.locate(56)
    mix.close()


@pytest.mark.parametrize("workers", [0, 2])
def test_a_loader_draws_the_same_samples_on_0_or_n_workers(two_datasets, workers):
    """Through torch's DataLoader, each sample keeps its own dataset's layout (dims and loss mask), and the batches
    are the same whether samples are decoded in the process or in workers."""
    single, dual = (DexdataReader(p) for p in two_datasets)
    layouts = {7: list(range(7)), 14: [*range(7), *range(8, 15)]}
    sets = [DexDataset(r, Pipeline([Chunk(4), PadDims(16, layouts[r.meta.action_dim])]), image_keys=[])
            for r in (single, dual)]
    sampler = WeightedSampler([len(single), len(dual)], [1.0, 1.0], seed=3)
    loader = make_loader(torch.utils.data.ConcatDataset(sets), 8, num_workers=workers, sampler=sampler)
    got = [(b["episode"].tolist(), b["frame"].tolist(), b["action_dim_mask"].numpy()) for b in loader]
    expect = [DatasetMix([single, dual], [1, 1], ["s", "d"]).locate(i) for i in sampler]
    assert len(got) == len(expect) // 8
    for i, (episodes, frames, masks) in enumerate(got):
        for j in range(8):
            k, index = expect[8 * i + j]
            reader = (single, dual)[k]
            assert (episodes[j], frames[j]) == reader.locate(index)
            assert np.flatnonzero(masks[j]).tolist() == layouts[reader.meta.action_dim]
    assert len({len(np.flatnonzero(m)) for _, _, ms in got for m in ms}) == 2  # both datasets were drawn
