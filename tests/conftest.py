"""Shared test set-up: GPU tests skip without CUDA; helpers for building datasets."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SVT_LOG", "1")  # quiet the AV1 encoder's banner
os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports mujoco (dostwins sets it too)


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:  # noqa: BLE001 - a probe: whatever fails, there is no usable GPU
        return False


def pytest_collection_modifyitems(config, items):
    if _cuda():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def twin_dataset(tmp_path_factory):
    """Three pick_cube episodes (32 px views), collected once per test process."""
    from .twins import collect_twin

    return collect_twin(tmp_path_factory.mktemp("twin") / "pick_cube")


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A real checkpoint from one step of the real trainer (tiny OFT); tests edit copies of it, never it."""
    from .checkpoints import train_tiny_checkpoint

    return train_tiny_checkpoint(tmp_path_factory.mktemp("tiny_checkpoint"))
