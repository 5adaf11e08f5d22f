"""Shared test set-up: GPU tests skip without CUDA; helpers for building datasets."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SVT_LOG", "1")  # quiet the AV1 encoder's banner
os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports mujoco (dostwins sets it too)


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # torch, open3d; numpy's BLAS


def pytest_configure(config):
    """Under xdist (``-n N``), the cores shared out among the workers: each worker process (and what it starts)
    gets cpu_count // N threads for torch, OpenMP and BLAS instead of one per core each, which oversubscribed the
    cores N times over (their idle threads spin-wait: ~20% of the suite's CPU time on 2 cores). Set here, in the
    controller, before it starts the workers (they inherit it; jaxtyping's plugin imports numpy in each worker
    before any conftest runs). A value set in the environment wins."""
    n = getattr(config.option, "numprocesses", None)
    if not isinstance(n, int) or n < 2 or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    threads = str(max(1, (os.cpu_count() or 1) // n))
    for var in THREAD_VARS:
        os.environ.setdefault(var, threads)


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


@pytest.fixture
def one_torch_thread():
    """torch on one thread for a test (the two xdist workers share two cores), its count restored after; modules that
    train or run models take it with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
