"""Training on every GPU of the host over NCCL (DDP and FSDP2) follows the one-GPU loss curve with the same global
batch, within bf16 noise, over a few hundred steps. Needs two GPUs or more: marked ``gpu`` and ``multigpu``
(``pytest -m multigpu tests/dexvla/train/test_multigpu.py`` on such a host)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from .test_torchrun import EXAMPLE, NO_AUGMENT, _free_port

pytestmark = [pytest.mark.gpu, pytest.mark.multigpu]

STEPS = 300
GLOBAL_BATCH = 16
GPUS = torch.cuda.device_count()


def _train(dataset: Path, out: Path, gpus: int, strategy: str) -> list[float]:
    sets = [f"data.dataset_path={dataset}", f"trainer.output_dir={out}", f"trainer.max_steps={STEPS}",
            f"trainer.batch_size={GLOBAL_BATCH // gpus}", f"trainer.save_every={STEPS}", "trainer.log_every=1",
            "trainer.progress=false", "trainer.device=cuda", "trainer.precision=bf16", "trainer.compile=none",
            f"trainer.strategy={strategy}", "trainer.ema_decay=0", *NO_AUGMENT]
    launch = [sys.executable] if gpus == 1 else [
        sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={gpus}", f"--master_port={_free_port()}"]
    env = {**os.environ, "NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1"}
    if gpus == 1:
        env["CUDA_VISIBLE_DEVICES"] = env.get("CUDA_VISIBLE_DEVICES", "0").split(",")[0]
    cmd = [*launch, str(EXAMPLE), "--task", "train", *(a for s in sets for a in ("--set", s))]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env)
    assert res.returncode == 0, res.stderr[-4000:]
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def one_gpu(twin_dataset, tmp_path_factory) -> list[float]:
    if GPUS < 2:
        pytest.skip(f"needs 2 or more GPUs, this host has {GPUS}")
    return _train(twin_dataset, tmp_path_factory.mktemp("one") / "run", 1, "ddp")


@pytest.mark.parametrize("strategy", ["ddp", "fsdp"])
def test_every_gpu_follows_the_one_gpu_loss_curve(twin_dataset, one_gpu, tmp_path, strategy):
    if GLOBAL_BATCH % GPUS:
        pytest.skip(f"the global batch {GLOBAL_BATCH} does not split over {GPUS} GPUs")
    many = _train(twin_dataset, tmp_path / "run", GPUS, strategy)
    assert len(many) == len(one_gpu) == STEPS
    a, b = np.array(one_gpu), np.array(many)
    smooth = lambda x: np.convolve(x, np.ones(20) / 20, mode="valid")  # noqa: E731 - bf16 noise per step
    rel = np.abs(smooth(b) - smooth(a)) / smooth(a)
    assert a[-20:].mean() < 0.3 * a[:20].mean(), "the one-GPU run did not learn: nothing to compare"
    assert rel.max() < 0.1, f"{strategy} on {GPUS} GPUs: loss curve off by up to {rel.max():.1%} (20-step means)"
