"""The masked action loss every policy trains with, and the weight the training loop scales it by across processes
(torch only: the loop reads it without loading any policy).

Hybrid arms: actions are padded to ``action_dim`` (16: two 7-dim arms + grippers) with a per-sample
``action_dim_mask``; :func:`masked_action_loss` averages only over real dims of real (not padded) steps,
so single-arm and dual-arm episodes train one model.
"""

from __future__ import annotations

from typing import Any

import torch

Batch = dict[str, Any]


def loss_weights(batch: Batch, shape: tuple[int, int, int], device: torch.device,
                 dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[B, T, D] weights of the action loss: 1 on real dims (``action_dim_mask`` [B, D], from the PadDims stage) of
    real steps (not ``action_is_pad`` [B, T], from the Chunk stage). A batch without either mask is refused: a
    loss over padding would train silently on it."""
    require_masks(batch)
    b, t, d = shape
    w = batch["action_dim_mask"].to(device, dtype)[:, None, :].expand(b, t, d)
    return w * (~batch["action_is_pad"].to(device, torch.bool)).to(dtype)[:, :, None]


def require_masks(batch: Batch) -> None:
    """KeyError unless ``batch`` has both padding masks (a loss over padding would train silently on it)."""
    for key, stage in (("action_dim_mask", "PadDims"), ("action_is_pad", "Chunk")):
        if key not in batch:
            raise KeyError(f"the training batch lacks {key!r} (the {stage} stage of the data pipeline adds it): "
                           "the loss would count padded targets")


def masked_action_loss(err: torch.Tensor, batch: Batch) -> torch.Tensor:
    """Mean of ``err`` [B, T, D] under :func:`loss_weights` (real dims of real steps)."""
    w = loss_weights(batch, tuple(err.shape), err.device, err.dtype)
    return (err * w).sum() / w.sum().clamp(min=1.0)


def batch_loss_weight(batch: Batch, horizon: int, action_dim: int) -> float:
    """The total weight :func:`masked_action_loss` divides by for this batch (how many real targets)."""
    n = batch["input_ids"].shape[0]
    return float(loss_weights(batch, (n, horizon, action_dim), torch.device("cpu")).sum().clamp(min=1.0))
