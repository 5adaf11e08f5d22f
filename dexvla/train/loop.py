"""The training loop: plain PyTorch, 1..N processes (DDP or FSDP2 through :mod:`dexvla.train.dist`).

One optimizer step = ``grad_accum`` micro-batches (gradient sync only on the last), then clipping,
AdamW, the schedule and the EMA. bf16 autocast on GPU, fp32 on the CPU. Every ``log_every`` steps the
losses of the interval are averaged over processes and written to ``metrics.jsonl``, to the progress
(:mod:`dexvla.progress`: a bar on a terminal, plain lines in a log) and, with ``trainer.tensorboard``, to
TensorBoard (a warning when it is not installed); every ``save_every`` steps (and at the end) a checkpoint is
written and the callbacks run on it. The loop knows the config's trainer section and the policies' loss
weights only: it loads no policy and no Exp.

Resuming restores weights, optimizer, schedule, EMA, every RNG and the data position (epoch and
batches into it): on the CPU a resumed run reproduces the uninterrupted run's losses bit for bit. The
lines an interrupted run logged after its checkpoint are cut from ``metrics.jsonl`` first
(:func:`cut_metrics`), so the steps the resumed run does again appear once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import torch
from torch import nn

from ..config import TrainerConfig
from ..data.fsio import BadLine, append_line, read_jsonl, write_atomic
from ..policies.loss import batch_loss_weight
from ..progress import Progress
from . import dist
from .optim import EMA
from .sharded import full_tensor

log = logging.getLogger("dexvla.train")


class Callback(Protocol):
    """Runs on rank 0 after every checkpoint; what it returns is logged (e.g. twin success rates)."""

    def on_checkpoint(self, step: int, path: Path) -> dict[str, float] | None: ...


@dataclass
class LoopState:
    step: int = 0  # optimizer steps done
    epoch: int = 0
    batches_into_epoch: int = 0
    samples_seen: int = 0  # over all processes

    def to_json(self) -> dict[str, int]:
        return dict(self.__dict__)


class ResumableSampler(torch.utils.data.Sampler[int]):
    """Wraps a sharded sampler (with ``set_epoch``) so the next pass can start ``skip`` indices in
    (resuming mid-epoch without decoding what was already trained on)."""

    def __init__(self, base: Any):
        self.base = base
        self.skip = 0

    def start(self, epoch: int, skip: int) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        idx = list(self.base)[self.skip:]
        self.skip = 0
        return iter(idx)

    def __len__(self) -> int:
        return len(self.base)


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """bf16 autocast where the precision asks for it (auto: on CUDA only)."""
    bf16 = precision == "bf16" or (precision == "auto" and device.type == "cuda")
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def global_share(batch: dict, policy: nn.Module, info: dist.DistInfo) -> float | torch.Tensor:
    """The factor that turns this rank's masked-mean loss into its share of the mean over every rank's
    targets: ranks whose batches hold different numbers of real targets (padded steps, single- and dual-arm
    samples) then give exactly the gradient of one process training on the union of their batches. With
    several processes it is a float32 tensor on the device (reading the all-reduced total would wait for it)."""
    if not info.distributed:
        return 1.0
    w = batch_loss_weight(batch, policy.cfg.horizon, policy.cfg.action_dim)
    total = torch.tensor([w], dtype=torch.float64, device=info.device)
    torch.distributed.all_reduce(total)
    return (w * info.world_size / total[0]).float()


METRICS_FILE = "metrics.jsonl"


def cut_metrics(path: Path, step: int) -> int:
    """Drop the lines of a metrics file (``metrics.jsonl``) logged after ``step``: what a run that resumes
    from the checkpoint of ``step`` logs again. The file is replaced atomically (a torn last line, from a
    kill while appending, goes too), and only when a line is dropped. Returns how many were; a line that is
    not a JSON object with an integer ``step`` is a ValueError naming its line."""
    path = Path(path)
    if not path.exists():
        return 0
    try:
        rows = read_jsonl(path)
    except BadLine as e:
        raise ValueError(f"{path}:{e.line}: not a metrics line (invalid JSON)") from None
    kept = []
    for i, row in rows:
        at = row.get("step") if isinstance(row, dict) else None
        if isinstance(at, bool) or not isinstance(at, int):
            raise ValueError(f"{path}:{i}: not a metrics line (no integer 'step')")
        if at <= step:
            kept.append(row)
    if len(kept) < len(rows):
        write_atomic(path, "".join(json.dumps(row) + "\n" for row in kept))
    return len(rows) - len(kept)


class MetricsLog:
    """metrics.jsonl (+ TensorBoard when asked for), rank 0 only. Each line is appended and fsynced by
    :func:`dexvla.data.fsio.append_line`, which first cuts off a line torn by a kill. TensorBoard asked for but not
    installed is one warning, and the run goes on without it."""

    def __init__(self, output_dir: Path, enabled: bool, tensorboard: bool):
        self.path = output_dir / METRICS_FILE
        self.enabled = enabled
        self.writer = None
        if enabled and tensorboard:
            try:  # an optional dependency (the tensorboard package), so imported only when asked for
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as e:
                log.warning("trainer.tensorboard is true, but TensorBoard cannot be loaded (%s: pip install "
                            "tensorboard): logging to %s only", e, self.path)
            else:
                self.writer = SummaryWriter(str(output_dir / "tensorboard"))

    def write(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        append_line(self.path, json.dumps({"step": step, **values}))
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train_step(model: nn.Module, policy: nn.Module, micro_batches: list[dict], optimizer: torch.optim.Optimizer,
               cfg: TrainerConfig, info: dist.DistInfo) -> dict[str, list[torch.Tensor]]:
    """One optimizer step: forward and backward over each micro-batch (gradients synchronized on the last
    only), clipping to ``cfg.max_grad_norm``, the optimizer's update. Returns the step's values to log as
    detached tensors (``loss`` and the policy's metrics per micro-batch, ``grad_norm``): nothing here waits
    for the GPU, so it can run ahead of the kernels it queues (:class:`Window` reads them at log time)."""
    optimizer.zero_grad(set_to_none=True)
    values: dict[str, list[torch.Tensor]] = {}
    for i, batch in enumerate(micro_batches):
        sync = i == len(micro_batches) - 1 or not isinstance(model, nn.parallel.DistributedDataParallel)
        scale = global_share(batch, policy, info)
        with (contextlib.nullcontext() if sync else model.no_sync()), autocast(info.device, cfg.precision):
            loss, metrics = model(batch)
            loss = loss * scale
            (loss / len(micro_batches)).backward()
        values.setdefault("loss", []).append(loss.detach())
        for k, v in metrics.items():
            values.setdefault(k, []).append(torch.as_tensor(v).detach())
    if cfg.max_grad_norm > 0:
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        values["grad_norm"] = [full_tensor(norm).detach()]  # FSDP2: a DTensor (replicated), read whole
    optimizer.step()
    return values


class Window:
    """The values of the steps since the last log, kept on the device until read.

    :meth:`means` (at log time) and :meth:`check` (before every checkpoint) read them back; a non-finite loss
    or gradient norm raises ``FloatingPointError`` naming its step, so weights that took a NaN step are never
    saved. The gradient norm is the same on every rank (gradients are all-reduced first), so with clipping on
    every rank stops at the same step, also when only one rank's loss went bad."""

    CHECKED = ("loss", "grad_norm")

    def __init__(self) -> None:
        self.values: dict[str, list[torch.Tensor]] = {}
        self.steps: dict[str, list[int]] = {k: [] for k in self.CHECKED}
        self.checked = {k: 0 for k in self.CHECKED}

    def add(self, step: int, values: dict[str, list[torch.Tensor]]) -> None:
        for k in self.CHECKED:
            self.steps[k] += [step] * len(values.get(k, []))
        for k, v in values.items():
            self.values.setdefault(k, []).extend(v)

    def check(self) -> None:
        for k in self.CHECKED:
            new = self.values.get(k, [])[self.checked[k]:]
            if not new:
                continue
            finite = torch.isfinite(torch.stack([x.float() for x in new])).tolist()
            if not all(finite):
                i = finite.index(False)
                what = "the loss" if k == "loss" else "the gradient norm"
                raise FloatingPointError(f"step {self.steps[k][self.checked[k] + i]}: {what} is {float(new[i])}")
            self.checked[k] += len(new)

    def means(self) -> dict[str, float]:
        self.check()
        return {k: float(torch.stack([x.float() for x in v]).mean()) for k, v in self.values.items() if v}


def train_loop(model: nn.Module, policy: nn.Module, loader: torch.utils.data.DataLoader, sampler: ResumableSampler,
               optimizer: torch.optim.Optimizer, scheduler: Any, cfg: TrainerConfig, info: dist.DistInfo,
               output_dir: Path, save: Callable[[LoopState], Path], state: LoopState, ema: EMA | None = None,
               callbacks: list[Callback] = ()) -> LoopState:
    """Train ``model`` (``policy`` wrapped for DDP/FSDP) until ``cfg.max_steps``; returns the final state.

    ``save(state)`` writes a checkpoint (called on every rank: FSDP gathers collectively; only rank 0
    writes) and returns its folder."""
    metrics = MetricsLog(output_dir, info.is_main, cfg.tensorboard)
    batch_size = loader.batch_size or 1
    per_epoch = len(loader)
    if per_epoch == 0:
        raise ValueError(f"the dataset gives no full batch of {batch_size} per process: lower trainer.batch_size")
    sampler.start(state.epoch, state.batches_into_epoch * batch_size)
    batches = iter(loader)
    progress = Progress("train", cfg.max_steps, initial=state.step, unit="steps", enabled=cfg.progress and info.is_main)
    window = Window()
    t_window, samples_window = time.perf_counter(), 0
    model.train()
    try:
        while state.step < cfg.max_steps:
            micro_batches = []
            for _ in range(cfg.grad_accum):
                if state.batches_into_epoch >= per_epoch:
                    state.epoch, state.batches_into_epoch = state.epoch + 1, 0
                    sampler.start(state.epoch, 0)
                    batches = iter(loader)
                micro_batches.append(next(batches))
                state.batches_into_epoch += 1
                n = micro_batches[-1]["input_ids"].shape[0] * info.world_size
                samples_window += n
                state.samples_seen += n
            window.add(state.step, train_step(model, policy, micro_batches, optimizer, cfg, info))
            scheduler.step()
            if ema is not None:
                ema.update(policy, state.step)
            state.step += 1
            status = None
            if state.step % cfg.log_every == 0 or state.step == cfg.max_steps:
                values = dist.all_reduce_mean(window.means(), info)
                elapsed = time.perf_counter() - t_window
                values["lr"] = optimizer.param_groups[0]["lr"]
                values["samples_per_s"] = samples_window / max(elapsed, 1e-9)
                metrics.write(state.step, values)
                status = (f"loss {values['loss']:.4f}, lr {values['lr']:.2e}, "
                          f"{values['samples_per_s']:.1f} samples/s")
                window, t_window, samples_window = Window(), time.perf_counter(), 0
            progress.update(1, status)
            if state.step % cfg.save_every == 0 or state.step == cfg.max_steps:
                window.check()
                path = save(state)
                if info.is_main:
                    for cb in callbacks:
                        result = cb.on_checkpoint(state.step, path)
                        if result:
                            metrics.write(state.step, {k: float(v) for k, v in result.items()})
                dist.barrier(info)
    finally:
        progress.close()
        metrics.close()
        stop_workers(loader)
    return state


def stop_workers(loader: torch.utils.data.DataLoader) -> None:
    """Stop a loader's worker processes now. Persistent workers otherwise live until the loader is garbage
    collected, and a process that exits first leaves their queues' semaphores to the resource tracker (the
    "leaked semaphore objects" warning at exit)."""
    it = getattr(loader, "_iterator", None)
    shutdown = getattr(it, "_shutdown_workers", None)  # torch's multiprocess iterator (no public close)
    if callable(shutdown):
        shutdown()
    loader._iterator = None
