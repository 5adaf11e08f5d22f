"""What training says while it runs: in a log file a plain line every few seconds (and at the end) instead of a
carriage-return redraw per step (the bar on a terminal: tests/dexvla/test_progress.py); TensorBoard off by default,
and one warning when it is asked for but not installed. The loop is the real one, on a two-parameter model."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import pytest
import torch
from torch import nn

from dexvla.config import TrainerConfig
from dexvla.train.dist import DistInfo, ShardedSampler
from dexvla.train.loop import LoopState, ResumableSampler, train_loop

CPU = DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"), backend=None)


class Tiny(nn.Module):
    """What the loop asks of a model: ``forward(batch) -> (loss, metrics)``."""

    def __init__(self) -> None:
        super().__init__()
        self.w = nn.Linear(2, 1)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        return self.w(batch["x"]).pow(2).mean(), {}


def train(out: Path, steps: int, **trainer) -> None:
    out.mkdir(parents=True, exist_ok=True)  # as run_training leaves it
    torch.manual_seed(0)
    data = [{"input_ids": torch.zeros(1, dtype=torch.long), "x": torch.randn(2)} for _ in range(8)]
    sampler = ResumableSampler(ShardedSampler(len(data), CPU))
    loader = torch.utils.data.DataLoader(data, batch_size=2, sampler=sampler, drop_last=True)
    model = Tiny()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    cfg = TrainerConfig(max_steps=steps, log_every=1, save_every=10_000, device="cpu", **trainer)
    train_loop(model, model, loader, sampler, optimizer, scheduler, cfg, CPU, out, lambda state: out, LoopState())


def test_a_log_file_gets_plain_lines(tmp_path, capfd):
    train(tmp_path / "log", steps=60, progress=True)  # stderr is a file here, as when a run's output goes to a log
    err = capfd.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert lines[0] == "train: 0/60 steps done, 60 to run"
    assert lines[1].startswith("train: 1/60 steps (loss ") and "samples/s), " in lines[1]
    assert lines[-1].startswith("train: 60/60 steps (loss ")
    assert len(lines) == 3  # steps a few ms apart: the start, the first and the last, not one per step
    assert len((tmp_path / "log" / "metrics.jsonl").read_text().splitlines()) == 60  # every step still recorded

    train(tmp_path / "quiet", steps=5, progress=False)
    assert capfd.readouterr().err == ""


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is not None, reason="tensorboard is installed here")
def test_tensorboard_is_off_by_default_and_a_missing_one_is_said_once(tmp_path, caplog):
    assert TrainerConfig().tensorboard is False
    with caplog.at_level(logging.WARNING, logger="dexvla.train"):
        train(tmp_path / "default", steps=3, progress=False)
    assert not caplog.records
    with caplog.at_level(logging.WARNING, logger="dexvla.train"):
        train(tmp_path / "asked", steps=3, progress=False, tensorboard=True)
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "trainer.tensorboard is true, but TensorBoard cannot be loaded"]
    assert "pip install tensorboard" in caplog.text and not (tmp_path / "asked" / "tensorboard").exists()
    assert [json.loads(line)["step"] for line in (tmp_path / "asked" / "metrics.jsonl").read_text().splitlines()] == \
        [1, 2, 3]
