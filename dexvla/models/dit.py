"""A diffusion-transformer action head (the CogACT design): predicts the noise in a chunk of actions.

    cfg = dit_config("B", action_dim=7, horizon=16, cond_dim=4096)
    head = DiT(cfg)
    eps = head(noisy_actions, t, cognition_feature)          # [B, 16, 7]

Tokens are the T actions of the chunk (linear in-projection + learned positions). A condition vector,
``MLP(sinusoidal(t)) + Linear(c)``, modulates every block through adaLN-zero (DiT, Peebles & Xie 2023):
per block it yields shift/scale/gate for the attention and the MLP branch, from a zero-initialized
projection, so each block starts as the identity. A block is self-attention over the action tokens, then
(when ``memory_dim`` is set) cross-attention to extra memory tokens through a zero-initialized output
projection (MemoryVLA), then a GELU MLP. A final adaLN layer and a zero-initialized linear map to
``action_dim``: a fresh head predicts exactly zero noise.

Classifier-free guidance: during training the condition ``c`` is replaced, per sample with probability
``class_dropout``, by a learned null condition; ``drop_cond`` chooses the replaced rows explicitly (the
unconditional branch at inference, see ``dexvla.models.diffusion.NoiseSchedule.ddim_sample``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

TIMESTEP_FREQ_DIM = 256  # width of the sinusoidal timestep features fed to the timestep MLP

DIT_SIZES: dict[str, tuple[int, int, int]] = {  # name -> (hidden, depth, heads)
    "tiny": (64, 2, 4),
    "S": (384, 6, 4),
    "B": (768, 12, 12),
    "L": (1024, 24, 16),
}


@dataclass(kw_only=True)
class DiTConfig:
    """Shape of a DiT action head (keyword-only fields).

    ``horizon`` is the longest action chunk (positions are learned for that many tokens); ``cond_dim`` the
    width of the conditioning feature (e.g. the LLM hidden size); ``class_dropout`` the training probability
    of replacing the condition by the learned null condition; ``memory_dim`` the width of extra memory
    tokens to cross-attend to (``None``: no cross-attention layers at all).
    """

    action_dim: int
    horizon: int = 16
    cond_dim: int
    hidden: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0
    class_dropout: float = 0.1
    memory_dim: int | None = None

    def __post_init__(self) -> None:
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if not 0.0 <= self.class_dropout < 1.0:
            raise ValueError(f"class_dropout must be in [0, 1), got {self.class_dropout}")
        for name in ("action_dim", "horizon", "cond_dim", "hidden", "depth", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def dit_config(size: str, action_dim: int, horizon: int, cond_dim: int, **kw: object) -> DiTConfig:
    """The ``DIT_SIZES[size]`` preset; ``kw`` sets (or overrides) any other ``DiTConfig`` field."""
    if size not in DIT_SIZES:
        raise ValueError(f"unknown DiT size {size!r}; expected one of {list(DIT_SIZES)}")
    hidden, depth, heads = DIT_SIZES[size]
    fields = {"hidden": hidden, "depth": depth, "heads": heads, **kw}
    return DiTConfig(action_dim=action_dim, horizon=horizon, cond_dim=cond_dim, **fields)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of (possibly fractional) timesteps ``t [B]``: float32 [B, dim], ``[cos | sin]``.

    Frequencies fall geometrically from 1 to ``1 / max_period`` (the transformer position encoding).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x [B, T, H]`` scaled and shifted per sample by ``shift, scale [B, H]``."""
    return x * (1 + scale[:, None]) + shift[:, None]


class SelfAttention(nn.Module):
    """Multi-head self-attention over all tokens (no mask: an action chunk is seen whole)."""

    def __init__(self, hidden: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.proj = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, h = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, h // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, h))


class CrossAttention(nn.Module):
    """Pre-norm multi-head attention from the action tokens to memory tokens, zero-initialized output.

    ``memory_mask`` (bool [B, M], True = a real token) hides padding. A sample whose memory is all padding
    gets no contribution at all (rather than the NaN that attending to nothing would give).
    """

    def __init__(self, hidden: int, heads: int, memory_dim: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(hidden)
        self.memory_norm = nn.LayerNorm(memory_dim)
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(memory_dim, 2 * hidden)
        self.proj = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None) -> torch.Tensor:
        b, n, h = x.shape
        m = memory.shape[1]
        head_dim = h // self.heads
        q = self.q(self.norm(x)).view(b, n, self.heads, head_dim).transpose(1, 2)
        k, v = self.kv(self.memory_norm(memory)).view(b, m, 2, self.heads, head_dim).permute(2, 0, 3, 1, 4)
        attn_mask = has_memory = None
        if memory_mask is not None:
            has_memory = memory_mask.any(dim=-1)
            # rows with no real token attend to everything (finite result), then get zeroed below
            attn_mask = (memory_mask | ~has_memory[:, None])[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        out = self.proj(out.transpose(1, 2).reshape(b, n, h))
        if has_memory is not None:
            out = out * has_memory[:, None, None].to(out.dtype)
        return out


class DiTBlock(nn.Module):
    """Self-attention, optional cross-attention and MLP, the first and last gated by adaLN-zero."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        h = cfg.hidden
        self.norm1 = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(h, cfg.heads)
        self.cross_attn = CrossAttention(h, cfg.heads, cfg.memory_dim) if cfg.memory_dim is not None else None
        self.norm2 = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        mlp_hidden = int(h * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(h, mlp_hidden), nn.GELU(approximate="tanh"), nn.Linear(mlp_hidden, h))
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(h, 6 * h))

    def forward(self, x: torch.Tensor, cond: torch.Tensor, memory: torch.Tensor | None = None,
                memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.adaln(cond).chunk(6, dim=-1)
        x = x + gate_a[:, None] * self.attn(_modulate(self.norm1(x), shift_a, scale_a))
        if self.cross_attn is not None and memory is not None:
            x = x + self.cross_attn(x, memory, memory_mask)
        return x + gate_m[:, None] * self.mlp(_modulate(self.norm2(x), shift_m, scale_m))


class FinalLayer(nn.Module):
    """adaLN (shift, scale) then a linear map from hidden to ``action_dim``."""

    def __init__(self, hidden: int, action_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))
        self.linear = nn.Linear(hidden, action_dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaln(cond).chunk(2, dim=-1)
        return self.linear(_modulate(self.norm(x), shift, scale))


class DiT(nn.Module):
    """Noise predictor ``eps(x_t, t, c[, memory])`` for action chunks; see the module docstring."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.x_embed = nn.Linear(cfg.action_dim, h)
        self.pos_embed = nn.Parameter(torch.empty(1, cfg.horizon, h))
        self.t_embed = nn.Sequential(nn.Linear(TIMESTEP_FREQ_DIM, h), nn.SiLU(), nn.Linear(h, h))
        self.c_embed = nn.Linear(cfg.cond_dim, h)
        self.null_cond = nn.Parameter(torch.empty(cfg.cond_dim))
        self.blocks = nn.ModuleList(DiTBlock(cfg) for _ in range(cfg.depth))
        self.final = FinalLayer(h, cfg.action_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DiT's initialization: Xavier-uniform linears with zero biases, N(0, 0.02) embeddings, then zeros
        for every adaLN projection, every cross-attention output and the final linear (all blocks start as
        the identity and the head outputs 0)."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.null_cond, std=0.02)
        for layer in self.t_embed[0], self.t_embed[2]:
            nn.init.normal_(layer.weight, std=0.02)
        zero_init = [self.final.adaln[1], self.final.linear]
        for block in self.blocks:
            zero_init.append(block.adaln[1])
            if block.cross_attn is not None:
                zero_init.append(block.cross_attn.proj)
        for layer in zero_init:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def num_params(self, trainable_only: bool = False) -> int:
        """Number of parameters (only those with ``requires_grad`` when ``trainable_only``)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def condition(self, c: torch.Tensor, drop_cond: torch.Tensor | None = None) -> torch.Tensor:
        """``c [B, cond_dim]`` with the rows to drop replaced by the learned null condition.

        ``drop_cond`` (bool [B]) decides when given, in training and eval alike. Otherwise, in training,
        each row is dropped with probability ``class_dropout`` (drawn with the global RNG, so
        ``torch.manual_seed`` makes it repeatable); in eval nothing is dropped.
        """
        if drop_cond is None:
            if not self.training or self.cfg.class_dropout == 0:
                return c
            drop_cond = torch.rand(c.shape[0], device=c.device) < self.cfg.class_dropout
        return torch.where(drop_cond[:, None], self.null_cond.to(c.dtype), c)

    def forward(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor, memory: torch.Tensor | None = None,
                drop_cond: torch.Tensor | None = None, memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise [B, T, action_dim] for noisy actions ``x [B, T, action_dim]`` (``T <= horizon``).

        ``t``: timesteps, long or float, [B] or a scalar for the whole batch. ``c``: condition [B, cond_dim].
        ``memory``: optional tokens [B, M, memory_dim] (needs ``cfg.memory_dim``; ``None`` skips the
        cross-attention), ``memory_mask``: bool [B, M], True for real tokens. ``drop_cond``: see
        ``condition``.
        """
        b, n, _ = x.shape
        if n > self.cfg.horizon:
            raise ValueError(f"chunk of {n} actions is longer than the horizon {self.cfg.horizon}")
        if memory is not None and self.cfg.memory_dim is None:
            raise ValueError("memory given, but the DiT was built without memory_dim")
        if t.dim() == 0:
            t = t.expand(b)
        temb = timestep_embedding(t, TIMESTEP_FREQ_DIM).to(self.x_embed.weight.dtype)
        cond = self.t_embed(temb) + self.c_embed(self.condition(c, drop_cond))
        h = self.x_embed(x) + self.pos_embed[:, :n]
        for block in self.blocks:
            h = block(h, cond, memory, memory_mask)
        return self.final(h, cond)
