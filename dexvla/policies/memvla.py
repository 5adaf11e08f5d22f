"""MemoryVLA: CogACT plus a per-episode perceptual/cognitive memory.

Per frame the VLM gives the cognitive token (the ``<|action|>`` query's last hidden state) and
``per_tokens`` perceptual tokens (the frame's projected image tokens pooled by learned queries). Before
the DiT runs, :class:`~dexvla.models.memory.EpisodicMemory` retrieves from the episode's earlier entries
(cross-attention with age encoding), fuses the result in through a gate, and stores the current entry
(consolidating the most similar adjacent entries past ``mem_length``). The DiT is conditioned on the
fused cognitive token and cross-attends to the fused perceptual tokens.

Training runs groups of ``group_size`` frames of one episode, ``memory_stride`` frames apart (a batch holds
``batch_size / group_size`` such groups, frames in time order); the memory is reset per group and the
frames step through it in order, each stored after its retrieval. At inference the memory lives across
calls and ``reset()`` (a new episode) clears it; a batch row whose ``episode_start`` is True is cleared
before its step. A step's tokens are stored when at least ``memory_stride`` frames have passed since the
row's last stored entry, so the memory holds entries as far apart as training showed it, however often the
policy is called (every step under a temporal scheme, once a chunk under sync). Entries are stamped with
the batch's ``frame`` (the episode step the observation belongs to, as in training) when given, else with
a per-call counter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from transformers import PreTrainedTokenizerBase

from ..models.memory import CONSOLIDATIONS, FUSIONS, EpisodicMemory, MemoryConfig
from .base import register_policy, with_readout
from .cogact import CogACTConfig, CogACTPolicy
from .loss import Batch


GROUP_STARTS = ("episode", "any")


@dataclass
class MemVLAConfig(CogACTConfig):
    """MemoryVLA: CogACT's head plus a per-episode memory of earlier steps.

    Args:
        per_tokens: perceptual tokens pooled from each frame's image tokens.
        mem_length: steps a memory keeps before it consolidates (>= 1).
        retrieval_layers: cross-attention + MLP blocks of the retrieval.
        memory_heads: attention heads of the pooling and the retrieval (must divide the LLM's width).
        use_timestep_pe: add a sinusoidal encoding of each memory entry's age before retrieval.
        fusion: gate (a learned sigmoid gate between current and retrieved tokens) | add (their sum).
        consolidate: tome (merge the most similar adjacent entries) | fifo (drop the oldest).
        group_size: frames of one episode per training group (>= 1; divides trainer.batch_size).
        memory_stride: frames between the memory's entries (>= 1; None: ``horizon``, one entry per chunk
            executed whole): a training group's frames are this far apart, and at inference a step is stored
            once this many frames have passed since the last stored one. 1 with calls every step is the
            consecutive-frame groups of the reference; with chunks executed whole those train on entries 1
            frame apart and run on entries a chunk apart.
        group_start: where training groups begin: "episode" (within the first stride of an episode, so the
            memory holds the episode from its start, as at inference; frames past the group's span are not
            trained on, so size ``group_size`` x ``memory_stride`` to the episodes) | "any" (every frame that
            leaves room for the group: all frames trained on, the memory missing what came before the group).
    """

    per_tokens: int = 4
    mem_length: int = 16
    retrieval_layers: int = 2
    memory_heads: int = 4
    use_timestep_pe: bool = True
    fusion: str = "gate"
    consolidate: str = "tome"
    group_size: int = 16
    memory_stride: int | None = None
    group_start: str = "episode"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.group_size < 1:
            raise ValueError(f"model.group_size must be >= 1, got {self.group_size}")
        if self.memory_stride is not None and self.memory_stride < 1:
            raise ValueError(f"model.memory_stride must be >= 1 or None (the horizon), got {self.memory_stride}")
        if self.group_start not in GROUP_STARTS:
            raise ValueError(f"model.group_start must be one of {GROUP_STARTS}, got {self.group_start!r}")
        if self.fusion not in FUSIONS or self.consolidate not in CONSOLIDATIONS:
            raise ValueError(f"model.fusion must be one of {FUSIONS} and model.consolidate one of {CONSOLIDATIONS}")

    @property
    def stride(self) -> int:
        """Frames between memory entries (``memory_stride``, resolved)."""
        return self.horizon if self.memory_stride is None else self.memory_stride


class PerceptualPool(nn.Module):
    """Learned queries attend over a frame's image tokens [B, N, H] -> K perceptual tokens [B, K, H]."""

    def __init__(self, dim: int, tokens: int, heads: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(tokens, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        kv = self.norm(x)
        q = self.queries[None].expand(x.shape[0], -1, -1).to(x.dtype)
        return self.attn(q, kv, kv, need_weights=False)[0]


@register_policy
class MemVLAPolicy(CogACTPolicy):
    name = "memvla"
    config_class = MemVLAConfig

    def __init__(self, cfg: MemVLAConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        h = self.vlm.hidden_size
        self.pool = PerceptualPool(h, cfg.per_tokens, cfg.memory_heads)
        self.memory = EpisodicMemory(MemoryConfig(
            dim=h, per_tokens=cfg.per_tokens, mem_length=cfg.mem_length, retrieval_layers=cfg.retrieval_layers,
            heads=cfg.memory_heads, use_timestep_pe=cfg.use_timestep_pe, fusion=cfg.fusion,
            consolidate=cfg.consolidate))
        self._live_rows = 0
        self._t = torch.zeros(0)
        self._stored = torch.zeros(0)  # [B]: frame of each row's last stored entry (-inf: none yet)

    def memory_dim(self) -> int:
        return self.vlm.hidden_size  # the DiT cross-attends to the fused perceptual tokens

    def tokens(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(cognitive [B, H] (with the spatial readout when the policy has one), perceptual [B, K, H]) of every frame
        of the batch."""
        embeds, mask, features = self.prefix_features(batch)
        hidden = self.vlm(embeds, mask)
        slots = batch["input_ids"].to(self.device) == self.vlm.image_pad_id
        image = embeds[slots].view(embeds.shape[0], -1, embeds.shape[-1])
        return with_readout(hidden[:, -1], self.read(features, query=hidden[:, -1])), self.pool(image)


    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        cog, per = self.tokens(batch)
        g = self.cfg.group_size
        n = cog.shape[0]
        if n % g:
            raise ValueError(f"a MemoryVLA batch holds whole groups: batch of {n} frames, group_size {g}")
        e = n // g
        if "frame" not in batch:
            raise KeyError("MemoryVLA training needs each sample's 'frame' index")
        times = batch["frame"].to(self.device).float().view(e, g)
        cog_g, per_g = cog.view(e, g, *cog.shape[1:]), per.view(e, g, *per.shape[1:])
        self.memory.reset(e, device=self.device, dtype=cog.dtype)
        fused_c, fused_p = [], []
        for k in range(g):  # frames in time order through the group's memory
            c, p = self.memory.step(cog_g[:, k], per_g[:, k], times[:, k])
            fused_c.append(c)
            fused_p.append(p)
        self.memory.reset(0, device=self.device, dtype=cog.dtype)
        cond = torch.stack(fused_c, dim=1).reshape(n, -1)
        mem = torch.stack(fused_p, dim=1).reshape(n, *per.shape[1:])
        return self.diffusion_loss(cond, batch, memory=mem), {}

    stateful = True

    def reset(self) -> None:
        self.memory.reset(0)
        self._live_rows = 0
        self._t = torch.zeros(0)
        self._stored = torch.zeros(0)

    def session_state(self) -> dict[str, Any]:
        bank = self.memory.bank  # its tensors are replaced, never written in place: references suffice
        return {"bank": (bank.cog, bank.per, bank.timesteps, bank._lengths), "rows": self._live_rows, "t": self._t,
                "stored": self._stored}

    def load_session_state(self, state: dict[str, Any] | None) -> None:
        if state is None:
            self.reset()
            return
        bank = self.memory.bank
        bank.cog, bank.per, bank.timesteps, bank._lengths = state["bank"]
        self._live_rows, self._t, self._stored = state["rows"], state["t"], state["stored"]

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """One control step of B running episodes; the memory carries over to the next call."""
        cog, per = self.tokens(batch)
        b = cog.shape[0]
        if self._live_rows != b:
            self.memory.reset(b, device=self.device, dtype=cog.dtype)
            self._live_rows = b
            self._t = torch.zeros(b, device=self.device)
            self._stored = torch.full((b,), -math.inf, device=self.device)
        elif "episode_start" in batch:
            start = batch["episode_start"].to(self.device, torch.bool)
            self.memory.reset_rows(start)
            self._t = torch.where(start, 0.0, self._t)
            self._stored = torch.where(start, -math.inf, self._stored)
        times = batch["frame"].to(self.device).float() if "frame" in batch else self._t
        store = times - self._stored >= self.cfg.stride
        c, p = self.memory.step(cog, per, times, store=store)
        self._stored = torch.where(store, times, self._stored)
        self._t = times + 1
        return self.sample(c, memory=p, generator=generator, noise=noise)
