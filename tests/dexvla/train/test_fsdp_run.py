"""An Exp trained with ``trainer.strategy=fsdp`` under ``torchrun --nproc_per_node=2`` on the CPU (gloo): FSDP2 shards
the parameters, and the run trains exactly as one process on the union of the ranks' batches; its checkpoints hold
the whole weights, the whole optimizer state (parameters by name) and the EMA, so it resumes on another number of
processes: an FSDP checkpoint on one process, a one-process checkpoint under FSDP, both continuing the same losses."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dexvla.models.weights import read_tensors

from .test_torchrun import EXAMPLE, NO_AUGMENT, _free_port

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
STEPS = 4


def _sets(dataset: Path, out: Path, batch: int, *extra: str) -> list[str]:
    pairs = [f"data.dataset_path={dataset}", f"trainer.output_dir={out}", f"trainer.max_steps={STEPS}",
             f"trainer.batch_size={batch}", "trainer.save_every=2", "trainer.log_every=1", "trainer.progress=false",
             "data.num_workers=0", "model.vlm.image_size=32", "trainer.device=cpu", "trainer.ema_decay=0.5",
             *NO_AUGMENT, *extra]
    return [a for p in pairs for a in ("--set", p)]


def _train(dataset: Path, out: Path, *, ranks: int, resume: bool = False) -> None:
    launch = [sys.executable] if ranks == 1 else [
        sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}", f"--master_port={_free_port()}"]
    strategy = [] if ranks == 1 else ["trainer.strategy=fsdp"]
    cmd = [*launch, str(EXAMPLE), "--task", "train", *_sets(dataset, out, 4 // ranks, *strategy),
           *(["--resume"] if resume else [])]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    assert res.returncode == 0, res.stderr[-4000:]


def _losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def _resumed_copy(run: Path, dest: Path) -> Path:
    """``run`` cut back to its step-2 checkpoint, as if it had stopped there."""
    shutil.copytree(run, dest)
    shutil.rmtree(dest / f"checkpoint-{STEPS:08d}")
    return dest


def _weights_close(a: Path, b: Path, name: str = "model.safetensors") -> None:
    x, y = read_tensors(a / name), read_tensors(b / name)
    assert x.keys() == y.keys()
    for k in x:
        torch.testing.assert_close(x[k], y[k], atol=2e-6, rtol=1e-4, msg=f"{name}: {k}")


@pytest.fixture(scope="module")
def runs(twin_dataset, tmp_path_factory) -> dict[str, Path]:
    """One process on batches of 4, and two FSDP ranks on batches of 2 each."""
    root = tmp_path_factory.mktemp("fsdp")
    out = {"one": root / "one", "fsdp": root / "fsdp"}
    _train(twin_dataset, out["one"], ranks=1)
    _train(twin_dataset, out["fsdp"], ranks=2)
    return out


def test_fsdp_trains_as_one_process_and_resumes_on_one(twin_dataset, runs, tmp_path):
    one, fsdp = _losses(runs["one"]), _losses(runs["fsdp"])
    assert len(fsdp) == STEPS
    assert fsdp == pytest.approx(one, rel=1e-5)  # every update the same: the optimizer holds the shards
    last = f"checkpoint-{STEPS:08d}"
    _weights_close(runs["one"] / last, runs["fsdp"] / last)
    _weights_close(runs["one"] / last, runs["fsdp"] / last, "trainer_state/ema.safetensors")
    assert (runs["fsdp"] / last / "model.safetensors").stat().st_size == \
        (runs["one"] / last / "model.safetensors").stat().st_size  # tied weights stored once, as one process does
    saved = json.loads((runs["fsdp"] / "checkpoint-00000002" / "trainer_state" / "optimizer.json").read_text())
    assert all(isinstance(p, str) for g in saved["value"]["param_groups"] for p in g["params"])

    resumed = _resumed_copy(runs["fsdp"], tmp_path / "fsdp_then_one")
    _train(twin_dataset, resumed, ranks=1, resume=True)
    assert _losses(resumed) == pytest.approx(one, rel=1e-5)  # step 4's loss follows step 3's AdamW update
    _weights_close(runs["one"] / last, resumed / last)


@pytest.mark.slow
def test_a_one_process_checkpoint_resumes_under_fsdp(twin_dataset, runs, tmp_path):
    resumed = _resumed_copy(runs["one"], tmp_path / "one_then_fsdp")
    _train(twin_dataset, resumed, ranks=2, resume=True)
    assert _losses(resumed) == pytest.approx(_losses(runs["one"]), rel=1e-5)
    last = f"checkpoint-{STEPS:08d}"
    _weights_close(runs["one"] / last, resumed / last)
    _weights_close(runs["one"] / last, resumed / last, "trainer_state/ema.safetensors")
