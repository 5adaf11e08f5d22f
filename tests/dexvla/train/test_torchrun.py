"""An Exp script under ``torchrun --nproc_per_node=2`` on the CPU (gloo): it trains, only rank 0 writes,
and its losses are those of one process training on the union of the ranks' batches (the single-process
batch of twice the size): the same loss before the first update and after it (the same gradients)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "oft_pick_cube_exp.py"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sets(dataset: Path, out: Path, batch: int) -> list[str]:
    pairs = [f"data.dataset_path={dataset}", f"trainer.output_dir={out}", "trainer.max_steps=2",
             f"trainer.batch_size={batch}", "trainer.save_every=2", "trainer.log_every=1", "trainer.progress=false",
             "data.num_workers=0", "model.vlm.image_size=32", "trainer.device=cpu"]
    return [a for p in pairs for a in ("--set", p)]


def _losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_process_ddp_matches_single_process(twin_dataset, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}",
           str(EXAMPLE), "--task", "train", *_sets(twin_dataset, tmp_path / "ddp", 2)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "ddp" / "checkpoint-00000002" / "model.safetensors").exists()
    assert len(_losses(tmp_path / "ddp")) == 2  # one line per step: rank 0 alone writes

    cmd = [sys.executable, str(EXAMPLE), "--task", "train", *_sets(twin_dataset, tmp_path / "one", 4)]
    single = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert single.returncode == 0, single.stderr[-3000:]
    ddp, one = _losses(tmp_path / "ddp"), _losses(tmp_path / "one")
    assert ddp[0] == pytest.approx(one[0], rel=1e-4)
    assert ddp[1] == pytest.approx(one[1], rel=1e-4)  # after one update: the same gradients
