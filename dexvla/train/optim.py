"""Optimizer, learning-rate schedule and EMA for the training loop.

Parameter groups follow the policy's modules (vision, projector, llm, head), each with its own peak
learning rate; biases and norm weights (1-D tensors) get no weight decay. The schedule is a linear
warmup over ``warmup_steps`` then cosine / linear decay to ``min_lr_ratio`` of the peak at ``max_steps``
(or constant).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import torch
from torch import nn

from ..config import OptimizerConfig
from .sharded import full_tensor

if TYPE_CHECKING:  # its type only: the loop imports this module without loading any policy
    from ..policies.base import VLAPolicy


def param_groups(policy: VLAPolicy, cfg: OptimizerConfig) -> list[dict]:
    """AdamW groups: one per (module, decay / no decay) that has trainable parameters."""
    groups = []
    for module, params in policy.param_groups().items():
        lr = getattr(cfg, f"{module}_lr")
        lr = cfg.lr if lr is None else lr
        trainable = [p for p in params if p.requires_grad]
        decay = [p for p in trainable if p.ndim >= 2]
        no_decay = [p for p in trainable if p.ndim < 2]
        for name, ps, wd in ((module, decay, cfg.weight_decay), (f"{module}.no_decay", no_decay, 0.0)):
            if ps:
                groups.append({"name": name, "params": ps, "lr": lr, "weight_decay": wd})
    if not groups:
        raise ValueError("nothing to train: every parameter is frozen (model.freeze)")
    return groups


def make_optimizer(policy: VLAPolicy, cfg: OptimizerConfig) -> torch.optim.AdamW:
    groups = param_groups(policy, cfg)
    fused = all(p.is_cuda for g in groups for p in g["params"])
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(cfg.betas[0], cfg.betas[1]), eps=cfg.eps,
                             **({"fused": True} if fused else {}))


def lr_factor(step: int, cfg: OptimizerConfig, max_steps: int) -> float:
    """The multiplier of every group's peak learning rate at optimizer step ``step``."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return 1.0
    span = max(max_steps - cfg.warmup_steps, 1)
    progress = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
    shape = 0.5 * (1 + math.cos(math.pi * progress)) if cfg.schedule == "cosine" else 1 - progress
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * shape


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimizerConfig,
                   max_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg, max_steps))


def ema_decay_at(decay: float, step: int) -> float:
    """The EMA's decay at optimizer step ``step`` (0 for the first update): ``min(decay, (1 + step) / (10 + step))``,
    so the average forgets its random initial weights early (a weight of 0.1 for the new weights at the first step,
    0.5 at the tenth) instead of keeping them through the first 1 / (1 - decay) steps: at 0.999 without the warm-up,
    37% of a 1000-step average would still be the initial weights."""
    return min(decay, (1.0 + step) / (10.0 + step))


class EMA:
    """Exponential moving average of the trainable parameters, kept in float32 beside the model (of an FSDP2
    run: beside each rank's shards, so that the average costs no more memory per rank than the weights), with a
    warm-up of its decay (:func:`ema_decay_at`)."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        """Fold the weights after optimizer step ``step`` (0 for the first; a resumed run goes on counting) in."""
        decay = ema_decay_at(self.decay, step)
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].lerp_(p.detach().float(), 1.0 - decay)

    def state_dict(self, model_state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``model_state`` (the model's whole state dict: ``model.state_dict()``, or an FSDP run's gathered one)
        with the averaged parameters in place of the live ones. Sharded averages are gathered, so every rank calls
        it; the ranks of an FSDP run but the first get their empty gathered state back empty."""
        state = {k: v.detach().clone() for k, v in model_state.items()}
        for n, v in self.shadow.items():
            whole = full_tensor(v)  # a sharded average: a collective, whether this rank keeps it or not
            if model_state:
                state[n] = whole.to(device=state[n].device, dtype=state[n].dtype)
        return state

    @torch.no_grad()
    def load(self, tensors: dict[str, torch.Tensor]) -> None:
        """The averages from whole tensors (a checkpoint's); a sharded average keeps its rank's shard."""
        missing = sorted(set(self.shadow) - set(tensors))
        if missing:
            raise ValueError(f"EMA state lacks {missing[:3]}{'...' if len(missing) > 3 else ''}")
        for n, shadow in self.shadow.items():
            if hasattr(shadow, "full_tensor"):  # a DTensor: this rank's part of the whole
                from torch.distributed.tensor import distribute_tensor

                shadow.copy_(distribute_tensor(tensors[n].to(shadow.device, shadow.dtype), shadow.device_mesh,
                                               shadow.placements))
            else:
                shadow.copy_(tensors[n])
