"""The torch Dataset: tensors and dtypes, collate, and workers that agree with a single process."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from dexvla.data.reader import DexdataReader
from dexvla.data.stats import compute_norm_stats
from dexvla.data.torch_dataset import DexDataset, collate, make_loader
from dexvla.data.transforms import Chunk, DeltaActions, Normalize, PadDims, Pipeline

from .helpers import make_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("td") / "ds", episodes=4, length=15, size=(32, 40), depth=True)


def pipeline(reader):
    m = reader.meta
    ns = compute_norm_stats(reader, "delta", 6, progress=False)
    return Pipeline([Chunk(6), DeltaActions("delta", m.non_delta_dims, m.periodic_dims), Normalize(ns.stats),
                     PadDims(16)])


def test_items_are_tensors_with_uint8_images(root):
    r = DexdataReader(root)
    ds = DexDataset(r, pipeline(r), image_size=(24, 24), depth=True)
    assert len(ds) == 60
    item = ds[17]
    assert item["images"]["images_1"].dtype == torch.uint8 and item["images"]["images_1"].shape == (24, 24, 3)
    assert item["depths"]["depths_1"].dtype == torch.float32 and item["depths"]["depths_1"].shape == (24, 24)
    assert item["actions"].shape == (6, 16) and item["actions"].dtype == torch.float32
    assert item["action_is_pad"].dtype == torch.bool and item["action_dim_mask"].sum() == 7
    assert (int(item["episode"]), int(item["frame"])) == (1, 2) and isinstance(item["prompt"], str)
    batch = collate([ds[i] for i in (0, 14, 30)])
    assert batch["images"]["images_2"].shape == (3, 24, 24, 3) and batch["state"].shape == (3, 16)
    assert batch["action_is_pad"][1].tolist() == [False] + [True] * 5 and len(batch["prompt"]) == 3


def test_workers_match_a_single_process(root):
    r = DexdataReader(root)
    ds = DexDataset(r, pipeline(r))
    ref = {i: ds[i] for i in range(len(ds))}
    seen = 0
    for batch in make_loader(ds, batch_size=4, num_workers=2, shuffle=True, seed=1, drop_last=False):
        for j in range(len(batch["prompt"])):
            ep, t = int(batch["episode"][j]), int(batch["frame"][j])
            want = ref[int(r._starts[ep]) + t]
            assert torch.equal(batch["images"]["images_1"][j], want["images"]["images_1"])
            assert torch.equal(batch["actions"][j], want["actions"])
            seen += 1
    assert seen == len(ds)


def test_workers_do_not_rebuild_the_index(root, monkeypatch):
    """Workers get the index with the dataset; none of them lists or counts the jsonl files again."""
    r = DexdataReader(root)
    ds = DexDataset(r, pipeline(r))
    import dexvla.data.index as index

    def forbidden(*a, **k):
        raise AssertionError("index rebuilt in a worker")

    monkeypatch.setattr(index, "build_cache", forbidden)
    monkeypatch.setattr(index, "count_lines", forbidden)
    n = sum(len(b["prompt"]) for b in make_loader(ds, batch_size=8, num_workers=2, drop_last=False))
    assert n == len(ds)
    state = pickle.loads(pickle.dumps(ds)).reader
    assert state._tables == {} and len(state.episodes) == 4  # the index travels, parsed episodes do not


def test_shuffle_is_seeded(root):
    ds = DexDataset(DexdataReader(root))
    first = [b["frame"].tolist() for b in make_loader(ds, batch_size=5, num_workers=0, seed=7)]
    again = [b["frame"].tolist() for b in make_loader(ds, batch_size=5, num_workers=0, seed=7)]
    other = [b["frame"].tolist() for b in make_loader(ds, batch_size=5, num_workers=0, seed=8)]
    assert first == again and first != other


def test_decoding_in_the_parent_before_forking_workers(root):
    """The parent decodes (and converts) frames first, then forks workers that decode too."""
    r = DexdataReader(root)
    ds = DexDataset(r, image_size=(20, 20))
    ds[3], ds[40]
    frames = [b["frame"] for b in make_loader(ds, batch_size=10, num_workers=2, drop_last=False)]
    assert sum(len(f) for f in frames) == 60
    np.testing.assert_array_equal(np.sort(np.concatenate(frames)), np.sort(np.tile(np.arange(15), 4)))
