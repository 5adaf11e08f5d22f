"""Per-episode working memory for a MemoryVLA-style policy (a CogACT policy with an episodic memory bank).

At every control step the VLM gives a *cognitive* token ``c_t`` [D] (the LLM's last hidden state) and
*perceptual* tokens ``p_t`` [K, D] (compressed image tokens). Before the action head runs:

1. **Retrieve**: the current tokens ``x = [c_t; p_t]`` [1+K, D] cross-attend to every token of every
   stored entry (:class:`MemoryRetrieval`), giving ``r`` [1+K, D].
2. **Fuse**: ``fused = g * x + (1 - g) * r`` with a learned gate ``g = sigmoid(W [x; r])`` (or ``x + r``).
3. **Store**: the current, un-fused entry ``(c_t, p_t, t)`` is appended to the bank (:class:`MemoryBank`);
   a bank longer than ``mem_length`` is consolidated, either by merging its two most similar *adjacent*
   entries ("tome", token merge) or by dropping its oldest entry ("fifo").

The bank holds B independent episodes at once (one row each) and is reset at the start of every episode
(:meth:`MemoryBank.reset`, or :meth:`MemoryBank.reset_rows` for the rows whose episode just ended).
:class:`EpisodicMemory` wires the three steps together.

Gradients: the bank never detaches what it stores, so when training runs G consecutive frames of an episode
through the model in one forward pass, the loss at frame g back-propagates through the retrievals into the
tokens (and so the VLM) of frames 0..g-1. Call :meth:`MemoryBank.detach` between training groups to cut
the graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

FUSIONS = ("gate", "add")
CONSOLIDATIONS = ("tome", "fifo")
# Initial bias of the fusion gate: sigmoid(3) ~ 0.95, so at init the fused tokens are ~the current tokens.
_GATE_BIAS = 3.0


@dataclass
class MemoryConfig:
    """Sizes and variants of the episodic memory.

    Attributes:
        dim: width D of the cognitive and perceptual tokens.
        per_tokens: number K of perceptual tokens per step.
        mem_length: most entries (steps) a bank row keeps; longer rows are consolidated.
        retrieval_layers: number of (cross-attention, MLP) blocks of the retrieval.
        heads: attention heads of each block (must divide ``dim``).
        use_timestep_pe: add a sinusoidal encoding of each entry's age to its tokens before retrieval.
        fusion: "gate" (learned sigmoid gate between current and retrieved tokens) or "add" (sum).
        consolidate: "tome" (merge the most similar adjacent pair) or "fifo" (drop the oldest entry).
    """

    dim: int
    per_tokens: int = 4
    mem_length: int = 16
    retrieval_layers: int = 2
    heads: int = 4
    use_timestep_pe: bool = True
    fusion: Literal["gate", "add"] = "gate"
    consolidate: Literal["tome", "fifo"] = "tome"

    def __post_init__(self) -> None:
        if self.dim < 1 or self.per_tokens < 0 or self.mem_length < 1 or self.retrieval_layers < 1:
            raise ValueError(f"dim, mem_length and retrieval_layers must be >= 1 and per_tokens >= 0: {self}")
        if self.heads < 1 or self.dim % self.heads:
            raise ValueError(f"heads ({self.heads}) must be >= 1 and divide dim ({self.dim})")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.consolidate not in CONSOLIDATIONS:
            raise ValueError(f"consolidate must be one of {CONSOLIDATIONS}, got {self.consolidate!r}")


def sinusoidal_encoding(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sinusoidal encoding of real-valued ``positions`` [...] -> [..., dim] (float32).

    The first half of the channels are ``sin(pos * f_i)``, the second half ``cos(pos * f_i)``, with
    frequencies ``f_i = 10000^(-i / (dim // 2))``; an odd ``dim`` gets a trailing zero channel.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half)
    angles = positions.to(torch.float32)[..., None] * freqs
    encoding = torch.cat([angles.sin(), angles.cos()], dim=-1)
    if dim % 2:
        encoding = F.pad(encoding, (0, 1))
    return encoding


class MemoryBank:
    """Stored (cognitive, perceptual, timestep) entries of B independent episodes.

    Each row b holds ``lengths()[b]`` valid entries, oldest first, in slots ``0 .. lengths()[b] - 1`` of
    ``cog`` [B, L, D], ``per`` [B, L, K, D] and ``timesteps`` [B, L]; slots past a row's length are zeros
    and ``valid`` [B, L] is False there. ``L`` (``capacity``) is the slot count shared by all rows: it grows
    by one per :meth:`add` up to ``mem_length`` and is never more.

    Timesteps are kept in float32 whatever the tokens' dtype (bfloat16 cannot count past 256 exactly).
    Nothing is detached: stored tokens keep their autograd history until :meth:`detach` (or a reset).
    Every update builds new tensors (no in-place writes), so earlier retrievals stay valid for backward.
    """

    def __init__(self, config: MemoryConfig, batch_size: int = 0, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        """An empty bank for ``batch_size`` episodes (call :meth:`reset` to size it for another batch)."""
        self.config = config
        self.reset(batch_size, device, dtype)

    def reset(self, batch_size: int, device: torch.device | str | None = None,
              dtype: torch.dtype = torch.float32) -> None:
        """Empty the bank and size it for ``batch_size`` episodes of tokens on ``device`` in ``dtype``."""
        d, k = self.config.dim, self.config.per_tokens
        self.cog = torch.zeros(batch_size, 0, d, device=device, dtype=dtype)
        self.per = torch.zeros(batch_size, 0, k, d, device=device, dtype=dtype)
        self.timesteps = torch.zeros(batch_size, 0, device=device, dtype=torch.float32)
        self._lengths = torch.zeros(batch_size, device=device, dtype=torch.long)

    def reset_rows(self, mask: torch.Tensor) -> None:
        """Empty the rows where the bool ``mask`` [B] is True (their episodes ended); other rows are kept."""
        if mask.shape != (self.batch_size,):
            raise ValueError(f"mask must have shape ({self.batch_size},), got {tuple(mask.shape)}")
        mask = mask.to(device=self._lengths.device, dtype=torch.bool)
        self.cog = self.cog.masked_fill(mask[:, None, None], 0)
        self.per = self.per.masked_fill(mask[:, None, None, None], 0)
        self.timesteps = self.timesteps.masked_fill(mask[:, None], 0)
        self._lengths = self._lengths.masked_fill(mask, 0)

    def add(self, cog: torch.Tensor, per: torch.Tensor, t: torch.Tensor, store: torch.Tensor | None = None) -> None:
        """Append one entry per row (``cog`` [B, D], ``per`` [B, K, D], timestep ``t`` [B]), then
        consolidate every row that went past ``mem_length`` entries. ``store`` (bool [B], default all): the
        rows that take their entry; the others are left as they were.

        Each add grows a row by one entry and rows never hold more than ``mem_length``, so one
        consolidation step (one merge or one drop) always brings a row back to ``mem_length``.
        """
        b, d, k = self.batch_size, self.config.dim, self.config.per_tokens
        if cog.shape != (b, d) or per.shape != (b, k, d) or t.shape != (b,):
            raise ValueError(f"expected cog ({b}, {d}), per ({b}, {k}, {d}) and t ({b},), got "
                             f"{tuple(cog.shape)}, {tuple(per.shape)} and {tuple(t.shape)}; "
                             f"reset the bank for this batch size first")
        if store is not None and store.shape != (b,):
            raise ValueError(f"store must have shape ({b},), got {tuple(store.shape)}")
        store = torch.ones(b, dtype=torch.bool, device=self._lengths.device) if store is None else \
            store.to(device=self._lengths.device, dtype=torch.bool)
        slot = torch.arange(self.capacity + 1, device=self._lengths.device)
        here = (slot[None] == self._lengths[:, None]) & store[:, None]  # [B, L+1]: the first free slot of each row
        self.cog = torch.where(here[:, :, None], cog[:, None], _with_empty_slot(self.cog))
        self.per = torch.where(here[:, :, None, None], per[:, None], _with_empty_slot(self.per))
        self.timesteps = torch.where(here, t.to(torch.float32)[:, None], _with_empty_slot(self.timesteps))
        self._lengths = self._lengths + store.long()
        if self.capacity > self.config.mem_length:
            self._consolidate()

    def _consolidate(self) -> None:
        """Shrink the rows holding ``mem_length + 1`` entries by one entry and drop the last slot.

        "fifo" drops entry 0. "tome" finds the adjacent pair (j, j+1) whose cognitive tokens have the
        highest cosine similarity and replaces it by one entry at slot j whose cog, per and timestep are
        the means of the pair's (the merged entry sits midway in time between the steps it summarises).
        The mean is unweighted, so an entry merged again and again weighs its older steps less and less.
        """
        m = self.config.mem_length
        over = self._lengths > m  # [B]; these rows are full, so all their slots are valid
        rows = torch.arange(self.batch_size, device=self._lengths.device)[:, None]
        if self.config.consolidate == "tome":
            with torch.no_grad():
                similarity = F.cosine_similarity(self.cog[:, :-1].float(), self.cog[:, 1:].float(), dim=-1)
            drop = similarity.argmax(dim=1) + 1  # [B]: the pair is (drop - 1, drop)
        else:
            drop = torch.zeros_like(self._lengths)
        slot = torch.arange(m, device=self._lengths.device)[None]
        source = slot + (slot >= drop[:, None]).long()  # [B, M]: every slot but `drop`, in order
        merge_here = slot == drop[:, None] - 1  # [B, M]; never true for "fifo"

        def shrink(x: torch.Tensor) -> torch.Tensor:
            kept = x[rows, source]
            if self.config.consolidate == "tome":
                dropped = x[rows[:, 0], drop]  # [B, ...]
                mask = merge_here.view(*merge_here.shape, *([1] * (x.dim() - 2)))
                kept = torch.where(mask, (kept + dropped[:, None]) / 2, kept)
            mask = over.view(-1, *([1] * (x.dim() - 1)))
            return torch.where(mask, kept, x[:, :m])

        self.cog, self.per, self.timesteps = shrink(self.cog), shrink(self.per), shrink(self.timesteps)
        self._lengths = self._lengths.clamp(max=m)

    def detach(self) -> None:
        """Cut the stored tokens' autograd history (between training groups); the contents stay."""
        self.cog, self.per = self.cog.detach(), self.per.detach()

    @property
    def batch_size(self) -> int:
        """Number of episodes (rows) B."""
        return self.cog.shape[0]

    @property
    def capacity(self) -> int:
        """Slot count L shared by all rows (>= every row's length, <= ``mem_length``)."""
        return self.cog.shape[1]

    @property
    def valid(self) -> torch.Tensor:
        """Bool [B, L]: True at the slots that hold an entry."""
        slot = torch.arange(self.capacity, device=self._lengths.device)
        return slot[None] < self._lengths[:, None]

    def lengths(self) -> torch.Tensor:
        """Number of entries of each row, long [B]."""
        return self._lengths.clone()

    def __len__(self) -> int:
        """Number of entries of the longest row (0 for an empty bank)."""
        return int(self._lengths.max()) if self.batch_size else 0


def _with_empty_slot(x: torch.Tensor) -> torch.Tensor:
    """``x`` [B, L, ...] with one more, zero, slot at the end: [B, L+1, ...]."""
    return torch.cat([x, x.new_zeros(x.shape[0], 1, *x.shape[2:])], dim=1)


class _RetrievalBlock(nn.Module):
    """Cross-attention from the current tokens to the memory tokens, then an MLP; post-LayerNorm residuals."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, h: torch.Tensor, memory: torch.Tensor, ignore: torch.Tensor) -> torch.Tensor:
        """``h`` [B, Q, D] attends to ``memory`` [B, S, D] except where ``ignore`` [B, S] is True."""
        attended, _ = self.attn(h, memory, memory, key_padding_mask=ignore, need_weights=False)
        h = self.norm1(h + attended)
        return self.norm2(h + self.mlp(h))


class MemoryRetrieval(nn.Module):
    """Retrieve from a :class:`MemoryBank` with the current tokens and fuse the result into them.

    Queries are the current tokens ``x = [cog; per]`` [B, 1+K, D]; keys and values are all tokens of all
    entries of the row, [B, L*(1+K), D], each LayerNorm-ed and given

    - a learned slot embedding telling the cognitive token and each perceptual token apart (also added
      to the queries), and
    - with ``use_timestep_pe``, the sinusoidal encoding of the entry's **age** ``t - t_entry`` (steps
      before the current step). Ages rather than absolute timesteps make retrieval depend only on how
      long ago something was seen, not on when the episode started.

    ``retrieval_layers`` blocks of (cross-attention, MLP) then a linear projection give ``r``. Fusion
    "gate": ``g = sigmoid(W [x; r] + b)``, ``fused = g * x + (1 - g) * r``, with ``W = 0`` and
    ``b = 3`` at init so that ``fused ~ x`` (g ~ 0.95); "add": ``fused = x + r``.

    A row whose bank holds no entry gets ``fused = x`` exactly (nothing retrieved). Its attention runs
    over its zero slots so the softmax never sees an all-masked row (no NaNs), and the result is dropped.
    """

    def __init__(self, config: MemoryConfig) -> None:
        super().__init__()
        self.config = config
        d = config.dim
        self.slot_embed = nn.Parameter(0.02 * torch.randn(1 + config.per_tokens, d))
        self.memory_norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(_RetrievalBlock(d, config.heads) for _ in range(config.retrieval_layers))
        self.out_proj = nn.Linear(d, d)
        self.gate = nn.Linear(2 * d, d) if config.fusion == "gate" else None
        if self.gate is not None:
            nn.init.zeros_(self.gate.weight)
            nn.init.constant_(self.gate.bias, _GATE_BIAS)

    def forward(self, cog: torch.Tensor, per: torch.Tensor, t: torch.Tensor,
                bank: MemoryBank) -> tuple[torch.Tensor, torch.Tensor]:
        """Fuse what ``bank`` recalls into the current tokens.

        Args:
            cog: current cognitive tokens [B, D].
            per: current perceptual tokens [B, K, D].
            t: current timesteps [B] (same unit as the bank's timesteps).
            bank: the memory of the same B episodes (not modified).

        Returns:
            ``(fused_cog [B, D], fused_per [B, K, D])``.
        """
        b, d, k = bank.batch_size, self.config.dim, self.config.per_tokens
        if cog.shape != (b, d) or per.shape != (b, k, d) or t.shape != (b,):
            raise ValueError(f"expected cog ({b}, {d}), per ({b}, {k}, {d}) and t ({b},) to match the bank, "
                             f"got {tuple(cog.shape)}, {tuple(per.shape)} and {tuple(t.shape)}")
        if bank.capacity == 0:
            return cog, per
        x = torch.cat([cog[:, None], per], dim=1)  # [B, 1+K, D]
        has_memory = bank.lengths() > 0  # [B]
        retrieved = self._retrieve(x, t, bank, has_memory)
        if self.gate is None:
            fused = x + retrieved
        else:
            g = torch.sigmoid(self.gate(torch.cat([x, retrieved], dim=-1)))
            fused = g * x + (1 - g) * retrieved
        fused = torch.where(has_memory[:, None, None], fused, x)
        return fused[:, 0], fused[:, 1:]

    def _retrieve(self, x: torch.Tensor, t: torch.Tensor, bank: MemoryBank,
                  has_memory: torch.Tensor) -> torch.Tensor:
        """The retrieved tokens r [B, 1+K, D] (meaningless in rows without memory)."""
        b, slots, tokens = bank.batch_size, bank.capacity, 1 + self.config.per_tokens
        memory = torch.cat([bank.cog[:, :, None], bank.per], dim=2)  # [B, L, 1+K, D]
        memory = self.memory_norm(memory) + self.slot_embed
        if self.config.use_timestep_pe:
            age = t.to(torch.float32)[:, None] - bank.timesteps  # [B, L]
            memory = memory + sinusoidal_encoding(age, self.config.dim).to(memory.dtype)[:, :, None]
        memory = memory.reshape(b, slots * tokens, self.config.dim)
        # Rows without memory attend to all their (zero) slots: an all-masked softmax would give NaNs.
        ignore = ~bank.valid & has_memory[:, None]  # [B, L]
        ignore = ignore[:, :, None].expand(b, slots, tokens).reshape(b, slots * tokens)
        h = x + self.slot_embed
        for block in self.blocks:
            h = block(h, memory, ignore)
        return self.out_proj(h)


class EpisodicMemory(nn.Module):
    """A :class:`MemoryRetrieval` together with the :class:`MemoryBank` of the episodes it is running.

    Per control step call :meth:`step`; call :meth:`reset` at the start of a batch of episodes and
    :meth:`reset_rows` when some of them end. The bank is plain state, not part of ``state_dict`` and not
    moved by ``.to()``: :meth:`reset` puts it on the module's device and dtype unless told otherwise.
    """

    def __init__(self, config: MemoryConfig) -> None:
        super().__init__()
        self.config = config
        self.retrieval = MemoryRetrieval(config)
        self.bank = MemoryBank(config)

    def reset(self, batch_size: int, device: torch.device | str | None = None,
              dtype: torch.dtype | None = None) -> None:
        """Empty the bank for ``batch_size`` new episodes (device and dtype default to the parameters')."""
        parameter = next(self.parameters())
        self.bank.reset(batch_size, parameter.device if device is None else device,
                        parameter.dtype if dtype is None else dtype)

    def reset_rows(self, mask: torch.Tensor) -> None:
        """Empty the bank rows where ``mask`` [B] is True (their episodes ended)."""
        self.bank.reset_rows(mask)

    def detach(self) -> None:
        """Cut the bank's autograd history (between training groups of frames)."""
        self.bank.detach()

    def step(self, cog: torch.Tensor, per: torch.Tensor, t: torch.Tensor,
             store: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Retrieve for the current tokens (``cog`` [B, D], ``per`` [B, K, D], timestep ``t`` [B]), then
        store them (un-fused) in the bank, in the rows ``store`` (bool [B], default all) names. Returns
        ``(fused_cog [B, D], fused_per [B, K, D])``."""
        fused = self.retrieval(cog, per, t, self.bank)
        self.bank.add(cog, per, t, store)
        return fused
