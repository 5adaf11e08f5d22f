"""An Exp script under ``torchrun --nproc_per_node=2`` on the CPU (gloo): it trains, only rank 0 writes,
and its losses are those of one process training on the union of the ranks' batches (the single-process
batch of twice the size): the same loss before the first update and after it (the same gradients). And the
multi-node launch: two torchrun "nodes" of one process each meeting at a c10d rendezvous endpoint, as two hosts
would (README "Several machines"), train the same run."""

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


# the example's training-view augmentation off: each process draws its own crops and jitter, so the ranks' batches
# together would not be the one process's batch (what these tests compare)
NO_AUGMENT = ["augment.crop_scale=[1,1]", "augment.crop_ratio=[1,1]", "augment.brightness=0", "augment.contrast=0",
              "augment.saturation=0", "augment.hue=0"]


def _sets(dataset: Path, out: Path, batch: int) -> list[str]:
    pairs = [f"data.dataset_path={dataset}", f"trainer.output_dir={out}", "trainer.max_steps=2",
             f"trainer.batch_size={batch}", "trainer.save_every=2", "trainer.log_every=1", "trainer.progress=false",
             "data.num_workers=0", "model.vlm.image_size=32", "trainer.device=cpu", *NO_AUGMENT]
    return [a for p in pairs for a in ("--set", p)]


def _losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def single(twin_dataset, tmp_path_factory) -> list[float]:
    """The losses of one process training on batches of 4 (what two ranks of 2 together see)."""
    out = tmp_path_factory.mktemp("single") / "one"
    cmd = [sys.executable, str(EXAMPLE), "--task", "train", *_sets(twin_dataset, out, 4)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    assert res.returncode == 0, res.stderr[-3000:]
    return _losses(out)


def test_two_process_ddp_matches_single_process(twin_dataset, tmp_path, single):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}",
           str(EXAMPLE), "--task", "train", *_sets(twin_dataset, tmp_path / "ddp", 2)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "ddp" / "checkpoint-00000002" / "model.safetensors").exists()
    assert len(_losses(tmp_path / "ddp")) == 2  # one line per step: rank 0 alone writes
    ddp = _losses(tmp_path / "ddp")
    assert ddp[0] == pytest.approx(single[0], rel=1e-4)
    assert ddp[1] == pytest.approx(single[1], rel=1e-4)  # after one update: the same gradients


def test_two_nodes_meeting_at_a_rendezvous_endpoint_train_as_two_processes(twin_dataset, tmp_path, single):
    """``torchrun --nnodes=2 --nproc-per-node=1 --rdzv-backend=c10d --rdzv-endpoint=HOST:PORT`` on each of two
    "hosts" (two launchers here): the rendezvous assigns the ranks; the output folder is shared, as a multi-node run
    needs (rank 0 writes the norm stats and tokenizer there, the other ranks read them)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=2", "--nproc-per-node=1", "--rdzv-backend=c10d",
           f"--rdzv-endpoint=127.0.0.1:{port}", "--rdzv-id=twin-run", str(EXAMPLE), "--task", "train",
           *_sets(twin_dataset, tmp_path / "nodes", 2)]
    nodes = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
             for _ in range(2)]
    outs = [n.communicate(timeout=600) for n in nodes]
    for n, (_out, err) in zip(nodes, outs, strict=True):
        assert n.returncode == 0, err[-3000:]
    assert (tmp_path / "nodes" / "checkpoint-00000002" / "model.safetensors").exists()
    losses = _losses(tmp_path / "nodes")
    assert len(losses) == 2 and "2 process(es)" in outs[0][1] + outs[1][1] + outs[0][0] + outs[1][0]
    assert losses[0] == pytest.approx(single[0], rel=1e-4)
    assert losses[1] == pytest.approx(single[1], rel=1e-4)
