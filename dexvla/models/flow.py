"""The pi0 action expert: a smaller transformer that attends jointly with the VLM's prefix, and the
flow-matching maths around it.

Shared attention. The prefix (images + prompt) never attends to the action suffix, so running the VLM
over the prefix alone gives exactly its half of a joint forward. :class:`PrefixKV` records every LLM
layer's keys and values (after RoPE, as attention sees them) during that forward; expert layer i then
attends over ``[prefix keys/values of LLM layer i ; its own suffix keys/values]``. The expert therefore
has the LLM's depth, KV-head count and head size, and its own (smaller) width and MLP. At inference the
prefix runs once and its recorded keys/values serve all denoising steps (a KV cache); in training the
same tensors carry gradients back into the VLM.

Time conditioning. pi0 concatenates the flow time's embedding to each action token (its policy's business); pi0.5's
expert takes it as ``cond`` [B, C] through adaptive RMSNorm (``cond_dim`` > 0): each layer's two norms scale and
shift their output and gate the residual branch they feed by projections of ``cond``, and so does the final norm
(no gate). The projections start at zero, so every layer starts as the identity (scale 1, shift 0, gate 0).

Flow matching (t = 1 noise, t = 0 data): ``x_t = t * eps + (1 - t) * a``, target velocity
``u = eps - a``, ``t ~ Beta(1.5, 1) * 0.999 + 0.001``; sampling integrates ``dx = v dt`` from t = 1
to 0 with ``steps`` Euler steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from transformers import PretrainedConfig


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat((-b, a), dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [B, heads, L, hd]; cos/sin [B, L, hd] (the LLM's rotary tables)."""
    return x * cos[:, None] + rotate_half(x) * sin[:, None]


class PrefixKV:
    """Records each LLM layer's (keys, values) [B, kv_heads, L, hd], after RoPE, while the VLM runs.

    Use as a context manager around the prefix forward: ``with PrefixKV(llm) as kv: vlm(...)``;
    then ``kv.layers[i]`` holds layer i's pair. Works for Qwen2/Qwen3/Llama-style attention
    (``k_proj``, ``v_proj``, optional ``k_norm``), with or without gradient checkpointing."""

    def __init__(self, decoder: nn.Module):
        self.attn = [layer.self_attn for layer in decoder.layers]
        self._parts: list[dict[str, torch.Tensor]] = [{} for _ in self.attn]
        self._handles: list = []

    def __enter__(self) -> PrefixKV:
        for i, attn in enumerate(self.attn):
            store = self._parts[i]
            self._handles.append(attn.register_forward_pre_hook(self._rope_hook(store), with_kwargs=True))
            key_src = attn.k_norm if hasattr(attn, "k_norm") else attn.k_proj
            self._handles.append(key_src.register_forward_hook(self._save(store, "k")))
            self._handles.append(attn.v_proj.register_forward_hook(self._save(store, "v")))
        return self

    def __exit__(self, *exc: object) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    @staticmethod
    def _rope_hook(store: dict):
        def hook(module: nn.Module, args: tuple, kwargs: dict) -> None:
            pe = kwargs.get("position_embeddings")
            if pe is None and len(args) > 1:
                pe = args[1]
            store["cos"], store["sin"] = pe
        return hook

    @staticmethod
    def _save(store: dict, key: str):
        def hook(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
            store[key] = output
        return hook

    def layer(self, i: int, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = self._parts[i]
        if "k" not in s:
            raise RuntimeError("PrefixKV recorded nothing: run the VLM inside the `with` block")
        b, length = s["k"].shape[:2]
        k = s["k"].reshape(b, length, -1, head_dim).transpose(1, 2)
        v = s["v"].reshape(b, length, -1, head_dim).transpose(1, 2)
        return apply_rope(k, s["cos"], s["sin"]), v

    def layers(self, head_dim: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [self.layer(i, head_dim) for i in range(len(self.attn))]


@dataclass
class ExpertShape:
    """Shapes the expert must share with the LLM (depth, KV heads, head size) and its own width."""

    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    hidden: int
    intermediate: int
    rms_eps: float = 1e-6


def expert_shape(llm_config: PretrainedConfig, hidden: int = 0, intermediate: int = 0) -> ExpertShape:
    """The expert for an LLM config: width ``hidden`` (default half the LLM's), MLP ``intermediate``
    (default 4x its width)."""
    head_dim = getattr(llm_config, "head_dim", None) or llm_config.hidden_size // llm_config.num_attention_heads
    hidden = hidden or llm_config.hidden_size // 2
    return ExpertShape(layers=llm_config.num_hidden_layers, heads=llm_config.num_attention_heads,
                       kv_heads=llm_config.num_key_value_heads, head_dim=head_dim, hidden=hidden,
                       intermediate=intermediate or 4 * hidden, rms_eps=getattr(llm_config, "rms_norm_eps", 1e-6))


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x.float()
        y = y * torch.rsqrt(y.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * self.weight.float()).to(x.dtype)


class AdaRMSNorm(nn.Module):
    """RMSNorm whose scale and shift (and, ``gated``, the gate of the residual branch it feeds) are projections of a
    conditioning vector; the projection starts at zero: scale 1, shift 0, gate 0."""

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6, gated: bool = True):
        super().__init__()
        self.eps = eps
        self.parts = 3 if gated else 2
        self.modulation = nn.Linear(cond_dim, self.parts * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(normalized x [B, S, dim], gate [B, 1, dim] or None) for x [B, S, dim] and cond [B, cond_dim]."""
        y = x.float()
        y = y * torch.rsqrt(y.pow(2).mean(-1, keepdim=True) + self.eps)
        mods = self.modulation(cond)[:, None].float().chunk(self.parts, dim=-1)
        y = y * (1 + mods[0]) + mods[1]
        return y.to(x.dtype), (mods[2].to(x.dtype) if self.parts == 3 else None)


def _norm(s: ExpertShape, cond_dim: int, gated: bool = True) -> nn.Module:
    return AdaRMSNorm(s.hidden, cond_dim, s.rms_eps, gated) if cond_dim else RMSNorm(s.hidden, s.rms_eps)


def _apply_norm(norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None) -> tuple[torch.Tensor, Any]:
    """(normalized x, the residual gate or None) of a plain or adaptive norm."""
    if isinstance(norm, AdaRMSNorm):
        if cond is None:
            raise ValueError("this expert is time-conditioned: pass its cond [B, cond_dim]")
        return norm(x, cond)
    return norm(x), None


def _residual(x: torch.Tensor, branch: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    return x + branch if gate is None else x + gate * branch


class ExpertLayer(nn.Module):
    def __init__(self, s: ExpertShape, cond_dim: int = 0):
        super().__init__()
        self.s = s
        self.norm1 = _norm(s, cond_dim)
        self.q = nn.Linear(s.hidden, s.heads * s.head_dim, bias=False)
        self.k = nn.Linear(s.hidden, s.kv_heads * s.head_dim, bias=False)
        self.v = nn.Linear(s.hidden, s.kv_heads * s.head_dim, bias=False)
        self.o = nn.Linear(s.heads * s.head_dim, s.hidden, bias=False)
        self.norm2 = _norm(s, cond_dim)
        self.gate = nn.Linear(s.hidden, s.intermediate, bias=False)
        self.up = nn.Linear(s.hidden, s.intermediate, bias=False)
        self.down = nn.Linear(s.intermediate, s.hidden, bias=False)

    def forward(self, x: torch.Tensor, prefix_kv: tuple[torch.Tensor, torch.Tensor],
                rope: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor,
                cond: torch.Tensor | None = None) -> torch.Tensor:
        s = self.s
        b, n, _ = x.shape
        h, gate = _apply_norm(self.norm1, x, cond)
        q = self.q(h).view(b, n, s.heads, s.head_dim).transpose(1, 2)
        k = self.k(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2)
        v = self.v(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2)
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        pk, pv = prefix_kv
        k = torch.cat([pk.to(k.dtype), k], dim=2)
        v = torch.cat([pv.to(v.dtype), v], dim=2)
        if s.heads != s.kv_heads:
            k = k.repeat_interleave(s.heads // s.kv_heads, dim=1)
            v = v.repeat_interleave(s.heads // s.kv_heads, dim=1)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = _residual(x, self.o(att.transpose(1, 2).reshape(b, n, s.heads * s.head_dim)), gate)
        h, gate = _apply_norm(self.norm2, x, cond)
        return _residual(x, self.down(F.silu(self.gate(h)) * self.up(h)), gate)


class ActionExpert(nn.Module):
    """The expert transformer over suffix embeddings [B, S, hidden] (see the module docstring); ``cond_dim`` > 0
    conditions every norm on a vector (adaptive RMSNorm)."""

    def __init__(self, s: ExpertShape, gradient_checkpointing: bool = False, cond_dim: int = 0):
        super().__init__()
        self.shape = s
        self.layers = nn.ModuleList(ExpertLayer(s, cond_dim) for _ in range(s.layers))
        self.norm = _norm(s, cond_dim, gated=False)
        self.gradient_checkpointing = gradient_checkpointing

    def forward(self, x: torch.Tensor, prefix_kv: list[tuple[torch.Tensor, torch.Tensor]],
                rope: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor,
                cond: torch.Tensor | None = None) -> torch.Tensor:
        """``prefix_kv``: per layer (k, v) [B, kv_heads, P, hd]; ``rope``: cos/sin [B, S, hd] at the
        suffix's positions; ``mask``: [B, 1, S, P + S] boolean (True = may attend); ``cond`` [B, cond_dim]: what a
        conditioned expert's norms read."""
        if len(prefix_kv) != len(self.layers):
            raise ValueError(f"the expert has {len(self.layers)} layers, the prefix {len(prefix_kv)}")
        for layer, kv in zip(self.layers, prefix_kv):
            if self.gradient_checkpointing and self.training:
                x = torch.utils.checkpoint.checkpoint(layer, x, kv, rope, mask, cond, use_reentrant=False)
            else:
                x = layer(x, kv, rope, mask, cond)
        return _apply_norm(self.norm, x, cond)[0]


def sincos_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sine-cosine embedding [B, dim] of flow times t [B] in [0, 1] (periods log-spaced)."""
    half = dim // 2
    frac = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** frac
    arg = t.double()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1).float()


def sample_time(batch: int, device: torch.device, generator: torch.Generator | None = None,
                alpha: float = 1.5, beta: float = 1.0) -> torch.Tensor:
    """t ~ Beta(alpha, beta) * 0.999 + 0.001 (more weight near the noise end), drawn from ``generator``."""
    # Beta(a, b) = X / (X + Y), X ~ Gamma(a), Y ~ Gamma(b); torch's Gamma takes no generator, so use
    # the inverse-CDF of Beta(a, 1) when b == 1 (the pi0 default), else the global RNG.
    if beta == 1.0:
        u = torch.rand(batch, device=device, generator=generator)
        t = u ** (1.0 / alpha)
    else:
        t = torch.distributions.Beta(alpha, beta).sample((batch,)).to(device)
    return t * 0.999 + 0.001


def flow_target(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_t, u): the noisy actions at time t [B] and the velocity the model must predict."""
    tt = t.view(-1, *([1] * (actions.dim() - 1)))
    return tt * noise + (1 - tt) * actions, noise - actions


def euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor,
                 steps: int) -> torch.Tensor:
    """Integrate ``velocity(x, t)`` from t = 1 (``noise``) to t = 0 in ``steps`` Euler steps."""
    if steps < 1:
        raise ValueError(f"flow steps must be >= 1, got {steps}")
    x, dt = noise, -1.0 / steps
    for i in range(steps):
        t = torch.full((x.shape[0],), 1.0 + i * dt, device=x.device, dtype=torch.float32)
        x = x + dt * velocity(x, t)
    return x
