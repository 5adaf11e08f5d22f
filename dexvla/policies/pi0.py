"""pi0: a flow-matching action expert sharing attention with the VLM.

Sequence: prefix = images + prompt (one bidirectional block), then the suffix = a state token (its own
block: it sees the prefix and itself) and ``horizon`` action tokens (a bidirectional block that sees
everything before it). The VLM runs over the prefix; the expert (:mod:`dexvla.models.flow`) runs over
the suffix attending to the prefix's per-layer keys and values. Action tokens embed the noisy chunk
together with the flow time (concatenated with a sine-cosine time embedding, then a 2-layer MLP); the
expert's outputs at the action tokens are the predicted velocity. Inference: the prefix once, then
``flow_steps`` Euler steps of the expert alone. With ``readout_views`` (dexvla.policies.base) a spatial
readout of the image tokens, at the expert's width, is added to every action token.

:class:`FlowExpertPolicy` holds what pi0 and pi0.5 (:mod:`dexvla.policies.pi05`) share: the prefix's keys and
values, the suffix layout, the flow loss and the sampler.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedTokenizerBase

from ..models.flow import ActionExpert, PrefixKV, euler_sample, expert_shape, flow_target, sample_time, sincos_embedding
from ..models.rtc import guided_euler_sample
from ..models.vlm import block_mask, positions
from .base import PolicyConfig, VLAPolicy, register_policy, with_readout
from .loss import Batch, masked_action_loss


# what the expert reads of the VLM's pass over the prefix: per-layer (k, v), the prefix's mask, the spatial readout
Prefix = tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor, "torch.Tensor | None"]


@dataclass
class Pi0Config(PolicyConfig):
    """pi0's head: a flow-matching action expert attending to every LLM layer's keys and values.

    Args:
        expert_hidden: the expert's width (0: half the LLM's width).
        expert_intermediate: the expert's MLP width (0: 4x its width).
        flow_steps: Euler steps of the flow at inference (>= 1).
        time_alpha: alpha of the training time distribution t ~ Beta(time_alpha, time_beta) (> 0).
        time_beta: beta of that distribution (> 0).
        use_state: feed the normalized state as a token before the actions.
    """

    horizon: int = 50
    expert_hidden: int = 0
    expert_intermediate: int = 0
    flow_steps: int = 10
    time_alpha: float = 1.5
    time_beta: float = 1.0
    use_state: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.flow_steps < 1:
            raise ValueError(f"model.flow_steps must be >= 1, got {self.flow_steps}")
        if self.time_alpha <= 0 or self.time_beta <= 0:
            raise ValueError("model.time_alpha and model.time_beta must be > 0")


class FlowExpertPolicy(VLAPolicy):
    """What pi0 and pi0.5 share: the VLM's per-layer keys and values of the bidirectional prefix, the suffix's block
    layout, the flow-matching loss and the Euler sampler (guided by real-time chunking's prefix when the batch has
    one). A subclass builds ``expert`` (an :class:`~dexvla.models.flow.ActionExpert`) and ``action_in``, and
    implements ``_velocity`` and ``_state``."""

    inpaints = True  # its sampler takes real-time chunking's guidance (dexvla.models.rtc)
    expert: ActionExpert
    action_in: nn.Linear

    def unused_parameters(self) -> list[nn.Parameter]:
        """Of the LLM's last layer the expert reads only keys and values: its queries, output projection
        and MLP, and the final norm, feed nothing."""
        last = self.vlm.decoder.layers[-1]
        used = {id(p) for m in (last.self_attn.k_proj, last.self_attn.v_proj, last.input_layernorm,
                                getattr(last.self_attn, "k_norm", None)) if m is not None for p in m.parameters()}
        dead = [p for p in last.parameters() if id(p) not in used] + list(self.vlm.decoder.norm.parameters())
        return super().unused_parameters() + dead

    def readout_width(self) -> int:
        """The readout is added to the expert's action tokens: the expert's width."""
        return expert_shape(self.vlm.llm.config, self.cfg.expert_hidden, self.cfg.expert_intermediate).hidden

    def _prefix(self, batch: Batch) -> Prefix:
        """Run the VLM over the bidirectional prefix; returns per-layer (k, v), the prefix mask and the spatial
        readout (None without one)."""
        embeds, mask, spatial = self.prefix(batch)
        new_block = (torch.arange(mask.shape[1], device=self.device) == 0).long()  # no host copy: graph-safe
        with PrefixKV(self.vlm.decoder) as kv:
            self.vlm(embeds, mask, mask_4d=block_mask(mask, new_block))
        return kv.layers(self.expert.shape.head_dim), mask, spatial

    def _suffix_state_tokens(self) -> int:
        """How many state tokens open the suffix (a block of their own, before the actions)."""
        return 0

    def _suffix_layout(self, prefix_mask: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """The suffix queries' [B, 1, S, P + S] mask and their rotary tables."""
        b, p = prefix_mask.shape
        n_state = self._suffix_state_tokens()
        s = n_state + self.cfg.horizon
        valid = torch.cat([prefix_mask, torch.ones((b, s), dtype=torch.bool, device=self.device)], dim=1)
        idx = torch.arange(p + s, device=self.device)  # block starts built on the device: graph-safe
        # blocks: the prefix, the state token (or the actions when there is none), the actions
        new_block = ((idx == 0) | (idx == p) | (idx == p + n_state)).long()
        mask = block_mask(valid, new_block)[:, :, p:]
        pos = positions(valid)[:, p:]
        rotary = self.vlm.decoder.rotary_emb
        cos, sin = rotary(torch.zeros(1, device=self.device, dtype=self._dtype()), pos)
        return mask, (cos, sin)

    def _dtype(self) -> torch.dtype:
        return self.action_in.weight.dtype

    def _velocity(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor, kv: list, mask: torch.Tensor,
                  rope: tuple[torch.Tensor, torch.Tensor], spatial: torch.Tensor | None) -> torch.Tensor:
        """The predicted velocity [B, T, D] (float32) of noisy actions ``x`` at flow times ``t`` [B]; ``spatial``:
        the readout [B, W] added to every action token (None: no readout)."""
        raise NotImplementedError

    def _state(self, batch: Batch) -> torch.Tensor:
        """What ``_velocity`` reads of the batch's state."""
        raise NotImplementedError

    def _flow_loss(self, batch: Batch, kv: list, prefix_mask: torch.Tensor,
                   spatial: torch.Tensor | None) -> torch.Tensor:
        """The masked MSE of the predicted velocity at a random time of the flow from the batch's actions."""
        actions = batch["actions"].to(self.device).float()
        mask, rope = self._suffix_layout(prefix_mask)
        noise = torch.randn_like(actions)
        t = sample_time(actions.shape[0], self.device, alpha=self.cfg.time_alpha, beta=self.cfg.time_beta)
        x_t, u = flow_target(actions, noise, t)
        v = self._velocity(x_t.to(self._dtype()), t, self._state(batch), kv, mask, rope, spatial)
        return masked_action_loss(F.mse_loss(v, u, reduction="none"), batch)

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        kv, pmask, spatial = self._prefix(batch)
        mask, rope = self._suffix_layout(pmask)
        state = self._state(batch)
        b = pmask.shape[0]
        if noise is None:
            noise = torch.randn((b, self.cfg.horizon, self.cfg.action_dim), device=self.device, generator=generator)

        def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self._velocity(x.to(self._dtype()), t, state, kv, mask, rope, spatial)

        if "rtc_target" in batch:  # real-time chunking: inpaint from the previous chunk's executing prefix
            return guided_euler_sample(velocity, noise, self.cfg.flow_steps, batch["rtc_target"],
                                       batch["rtc_weights"])
        return euler_sample(velocity, noise, self.cfg.flow_steps)


@register_policy
class Pi0Policy(FlowExpertPolicy):
    name = "pi0"
    config_class = Pi0Config

    def __init__(self, cfg: Pi0Config, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        s = expert_shape(self.vlm.llm.config, cfg.expert_hidden, cfg.expert_intermediate)
        self.expert = ActionExpert(s, gradient_checkpointing=cfg.gradient_checkpointing)
        w, d = s.hidden, cfg.action_dim
        self.state_in = nn.Linear(d, w)
        self.action_in = nn.Linear(d, w)
        self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
        self.action_out = nn.Linear(w, d)

    def _suffix_state_tokens(self) -> int:
        return int(self.cfg.use_state)

    def _velocity(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor, kv: list, mask: torch.Tensor,
                  rope: tuple[torch.Tensor, torch.Tensor], spatial: torch.Tensor | None) -> torch.Tensor:
        w = self.expert.shape.hidden
        a = self.action_in(x)
        temb = sincos_embedding(t, w).to(a.dtype)[:, None].expand(-1, a.shape[1], -1)
        tokens = with_readout(self.time_mlp(torch.cat([a, temb], dim=-1)), spatial)
        if self.cfg.use_state:
            tokens = torch.cat([self.state_in(state)[:, None], tokens], dim=1)
        out = self.expert(tokens, kv, rope, mask)
        return self.action_out(out[:, -self.cfg.horizon:]).float()

    def _state(self, batch: Batch) -> torch.Tensor:
        if not self.cfg.use_state:
            return torch.zeros(0)
        if "state" not in batch:
            raise KeyError("pi0 with use_state needs the batch's 'state'")
        return batch["state"].to(self.device, self._dtype())

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        kv, pmask, spatial = self._prefix(batch)
        return self._flow_loss(batch, kv, pmask, spatial), {}
