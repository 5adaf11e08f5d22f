"""Augmentation in a real run: the Exp's training samples are augmented (pixels only, bounded, the same per seed,
in DataLoader workers too), while the checkpoint's served pipeline and model input stay those of a clean run."""

from __future__ import annotations

import pytest
import torch

from dexvla.data.augment import AugmentViews
from dexvla.data.reader import DexdataReader
from dexvla.data.synthetic import write_synthetic
from dexvla.exp import OFTExp
from dexvla.exp.base import DatasetInfo
from dexvla.policies.checkpoint import read_checkpoint
from dexvla.policies.runtime import Observation, Policy
from dexvla.train.dist import DistInfo

JITTER = {"crop_scale": [0.85, 1.0], "crop_ratio": [0.9, 1.1], "brightness": 0.2, "contrast": 0.2,
          "saturation": 0.2, "hue": 0.02}


def _exp(dataset, out, seed: int = 0, augment: bool = True) -> OFTExp:
    exp = OFTExp()
    exp.data.dataset_path, exp.data.num_workers = str(dataset), 0
    t = exp.trainer
    t.output_dir, t.max_steps, t.save_every, t.batch_size, t.device, t.seed = str(out), 1, 1, 2, "cpu", seed
    t.progress, t.tensorboard = False, False
    exp.model.vlm.image_size, exp.model.horizon = 32, 4
    if augment:
        for k, v in JITTER.items():
            setattr(exp.augment, k, v)
    return exp


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("aug")
    dataset = write_synthetic(root / "ds", episodes=2, length=8, size=(40, 40), progress=False)
    torch.set_num_threads(1)
    exp = _exp(dataset, root / "run")
    folder = exp.train()
    return dataset, exp, Policy.from_checkpoint(folder, device="cpu"), folder


def _training_set(exp, policy, dataset):
    reader = DexdataReader(dataset)
    info = DatasetInfo.of(reader, list(policy.cameras.values()))
    return exp.build_dataset(reader, exp.build_pipeline(exp.norm_stats(reader), info), policy.processor, info)


def test_training_samples_are_augmented_within_a_bound_and_only_their_pixels(trained, tmp_path):
    dataset, exp, policy, _ = trained
    aug = _training_set(exp, policy, dataset)
    clean = _training_set(_exp(dataset, tmp_path, augment=False), policy, dataset)
    assert isinstance(aug.pipeline.stages[-1], AugmentViews)
    assert not any(isinstance(s, AugmentViews) for s in clean.pipeline.stages)
    diffs = []
    for i in range(0, len(aug), 3):
        a, c = aug[i], clean[i]
        assert a["pixels"].shape == c["pixels"].shape and a["pixels"].dtype == torch.uint8
        for key in ("actions", "state", "input_ids"):
            if key in c:
                assert torch.equal(torch.as_tensor(a[key]), torch.as_tensor(c[key])), key
        diffs.append(float((a["pixels"].float() - c["pixels"].float()).abs().mean()))
    assert min(diffs) >= 0 and max(diffs) < 0.25 * 255, diffs
    assert sum(d > 1.0 for d in diffs) >= len(diffs) // 2, diffs


def test_the_served_pipeline_and_model_input_are_a_clean_runs(trained, tmp_path):
    """The checkpoint records the augment section, yet serving builds the inference stages without it: a recorded
    frame reaches the model as the un-augmented training pixels."""
    dataset, exp, policy, folder = trained
    assert read_checkpoint(folder).sections["augment"]["brightness"] == 0.2
    assert not any(isinstance(s, AugmentViews) for s in policy.pipeline.stages)
    clean = _training_set(_exp(dataset, tmp_path, augment=False), policy, dataset)
    reader = DexdataReader(dataset)
    ep, frame = reader.locate(5)
    views = reader.images(ep, frame, list(policy.cameras.values()))
    seen = []
    batch = policy.batch
    policy.batch = lambda observations: seen.append(batch(observations)) or seen[-1]
    policy.act(Observation(images=views, state=reader.table(ep).state[frame], prompt="x"))
    assert torch.equal(seen[0]["pixels"][0], clean[5]["pixels"])


def _first_batches(exp, policy, dataset, workers: int, n: int = 2) -> list[torch.Tensor]:
    exp.data.num_workers = workers
    ds = _training_set(exp, policy, dataset)
    one = DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"), backend=None)
    loader = exp.build_loader(ds, exp.build_sampler(ds.reader, one), policy.processor)
    it = iter(loader)
    return [next(it)["pixels"] for _ in range(n)]


@pytest.mark.slow
def test_a_run_draws_the_same_augmentations_per_seed_in_dataloader_workers(trained, tmp_path):
    dataset, _, policy, _ = trained
    a = _first_batches(_exp(dataset, tmp_path / "a", seed=3), policy, dataset, workers=2)
    b = _first_batches(_exp(dataset, tmp_path / "b", seed=3), policy, dataset, workers=2)
    c = _first_batches(_exp(dataset, tmp_path / "c", seed=4), policy, dataset, workers=2)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    clean = _first_batches(_exp(dataset, tmp_path / "d", seed=3, augment=False), policy, dataset, workers=2)
    assert not any(torch.equal(x, y) for x, y in zip(a, clean))  # the workers did augment
    assert not all(torch.equal(x, y) for x, y in zip(a, c))
