"""Action tokens as the LLM's targets: logits over a run of reserved tokens, and FAST sequences
(:mod:`dexvla.models.fast`) as padded target batches and back.

A policy reserves ``n`` consecutive ``<|a_i|>`` tokens (ids ``start .. start + n - 1``); the LLM's logits are taken
over them only. For FAST, token i < vocab_size is FAST id i and ``<|a_{vocab_size}|>`` is the end token.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F

from ..models.fast import FastTokenizer, real_chunk
from ..models.vlm import DexboticVLM
from .loss import Batch, require_masks

log = logging.getLogger("dexvla.policies")
IGNORE = -100  # the target after a sequence's end (cross_entropy's ignore_index)
_warned = {"cut": False}


def token_logits(vlm: DexboticVLM, hidden: torch.Tensor, start: int, n: int) -> torch.Tensor:
    """Logits over the reserved tokens ``start .. start + n - 1`` only: hidden [..., H] -> [..., n]."""
    head = vlm.llm.get_output_embeddings()
    b = head.bias[start:start + n] if head.bias is not None else None
    return F.linear(hidden, head.weight[start:start + n], b)


def fast_targets(fast: FastTokenizer, batch: Batch, max_tokens: int) -> torch.Tensor:
    """[B, L] (CPU, long) FAST ids of each sample's target chunk (its real dims, padded steps holding the last real
    one), then the end id, then IGNORE; L is the longest sequence, at most ``max_tokens`` (longer ones are cut)."""
    require_masks(batch)
    actions = batch["actions"].detach().float().cpu().numpy()
    dims = batch["action_dim_mask"].cpu().numpy()
    pads = batch["action_is_pad"].cpu().numpy()
    seqs = [ids + [fast.end_id] for ids in fast.encode_batch([real_chunk(a, m, p)
                                                                for a, m, p in zip(actions, dims, pads)])]
    if any(len(s) > max_tokens for s in seqs) and not _warned["cut"]:
        log.warning("a FAST target of %d tokens is cut to model.fast.max_tokens=%d", max(map(len, seqs)), max_tokens)
        _warned["cut"] = True
    seqs = [s[:max_tokens] for s in seqs]
    out = torch.full((len(seqs), max(map(len, seqs))), IGNORE, dtype=torch.long)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = torch.tensor(s)
    return out


def fast_loss(logits: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean next-token cross entropy, token accuracy) over the targets that are not IGNORE: logits [B, L, n]."""
    targets = targets.to(logits.device)
    ce = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=IGNORE)
    with torch.no_grad():
        real = targets != IGNORE
        acc = ((logits.argmax(-1) == targets) & real).sum() / real.sum().clamp(min=1)
    return ce, acc.detach()


def decode_fast(fast: FastTokenizer, ids: torch.Tensor, dim_mask: torch.Tensor | None, action_dim: int) -> torch.Tensor:
    """Chunks [B, T, action_dim] (float32, CPU) of generated FAST ids [B, L]: each row up to its first end id, decoded
    into its real dims (``dim_mask`` [B, action_dim], None: all), zeros elsewhere."""
    rows = ids.cpu().tolist()
    masks = dim_mask.cpu().bool() if dim_mask is not None else torch.ones(len(rows), action_dim, dtype=torch.bool)
    out = torch.zeros(len(rows), fast.horizon, action_dim)
    for i, row in enumerate(rows):
        if fast.end_id in row:
            row = row[:row.index(fast.end_id)]
        real = masks[i].nonzero().flatten()
        out[i][:, real] = torch.from_numpy(fast.decode(row, len(real)))
    return out
