"""pi0.5: pi0's flow-matching action expert on the same backbone (:mod:`dexvla.policies.pi0`), with three changes:

- The flow time through adaptive RMSNorm: action tokens embed the noisy chunk alone; the time's sine-cosine
  embedding goes through a 2-layer MLP (SiLU after each layer) into ``cond``, from which every norm of the expert
  takes its scale and shift and every residual branch its gate (:class:`dexvla.models.flow.AdaRMSNorm`).
- The state in the prompt (``use_state``): each dim of the normalized state clipped to [-1, 1] and cut into
  ``state_bins`` bins, one reserved token ``<|s_i|>`` per dim, inserted before the ``<|action|>`` query; padded
  dims (``state_dim_mask``) are not attended. The suffix holds the action tokens only.
- Knowledge insulation (``fast_loss_weight`` > 0): after the prefix the VLM also reads the chunk's FAST tokens
  (:mod:`dexvla.models.fast`) as a causal block that the prefix does not see, with a next-token loss on them;
  the expert attends to the prefix's keys and values *detached*, so the flow loss trains the expert only and
  the FAST loss trains the VLM. The expert's action tokens do not attend to the FAST tokens. With
  ``fast_loss_weight`` 0 there are no FAST tokens and nothing is detached: the flow loss trains the VLM too.

Loss = flow MSE + ``fast_loss_weight`` x FAST cross entropy. Inference uses the flow expert only: the prefix
once, then ``flow_steps`` Euler steps (guided by real-time chunking's prefix when the batch has one); no FAST
token is generated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from transformers import PreTrainedTokenizerBase

from ..models import fast as fast_tokens
from ..models.fast import FastConfig
from ..models.flow import ActionExpert, PrefixKV, expert_shape, sincos_embedding
from ..models.tokenizer import action_token_ids, add_special_tokens, state_token_ids
from ..models.vlm import block_mask
from .action_tokens import IGNORE, fast_loss, fast_targets, token_logits
from .base import VLAPolicy, register_policy, with_readout
from .discrete import encode_bins
from .loss import Batch
from .pi0 import FlowExpertPolicy, Pi0Config, Prefix


@dataclass
class Pi05Config(Pi0Config):
    """pi0.5's head: pi0's flow expert with the flow time through adaptive RMSNorm, the state as tokens in the
    prompt, and the VLM trained on FAST action tokens behind a gradient stop (knowledge insulation).

    Args:
        use_state: give the VLM the normalized state as discretized tokens in the prompt (state_bins per dim).
        state_bins: bins (and reserved tokens) per state dim over the normalized range [-1, 1] (>= 2).
        fast_loss_weight: weight of the VLM's FAST-token loss in the total (>= 0). > 0: knowledge insulation (the
            expert's gradient stops at the VLM's keys and values); 0: no FAST tokens, the flow loss trains the VLM.
        fast: the FAST tokens' settings (dexvla.models.fast.FastConfig; used when fast_loss_weight > 0).
    """

    use_state: bool = True
    state_bins: int = 256
    fast_loss_weight: float = 1.0
    fast: FastConfig = field(default_factory=FastConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state_bins < 2:
            raise ValueError(f"model.state_bins must be >= 2, got {self.state_bins}")
        if not self.fast_loss_weight >= 0:
            raise ValueError(f"model.fast_loss_weight must be >= 0, got {self.fast_loss_weight}")


@register_policy
class Pi05Policy(FlowExpertPolicy):
    name = "pi05"
    config_class = Pi05Config

    def __init__(self, cfg: Pi05Config, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        s = expert_shape(self.vlm.llm.config, cfg.expert_hidden, cfg.expert_intermediate)
        w, d = s.hidden, cfg.action_dim
        self.expert = ActionExpert(s, gradient_checkpointing=cfg.gradient_checkpointing, cond_dim=w)
        self.action_in = nn.Linear(d, w)
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU())
        self.action_out = nn.Linear(w, d)
        self.state_start = state_token_ids(tokenizer, cfg.state_bins)[0] if cfg.use_state else -1
        self.fast = None
        if cfg.fast_loss_weight > 0:
            self.fast = fast_tokens.required(tokenizer, cfg.fast, cfg.horizon, "pi05 with model.fast_loss_weight > 0")
            self.fast_start = action_token_ids(tokenizer, cfg.fast.vocab_size + 1)[0]
            self.uses_lm_head = True  # the FAST logits

    @classmethod
    def prepare_tokenizer(cls, tokenizer: PreTrainedTokenizerBase, cfg: Pi05Config) -> PreTrainedTokenizerBase:
        return add_special_tokens(tokenizer, n_bins=cfg.fast.vocab_size + 1 if cfg.fast_loss_weight > 0 else 0,
                                  n_state_bins=cfg.state_bins if cfg.use_state else 0)

    @classmethod
    def fast_settings(cls, cfg: Pi05Config) -> FastConfig | None:
        return cfg.fast if cfg.fast_loss_weight > 0 else None

    def unused_parameters(self) -> list[nn.Parameter]:
        """Without FAST tokens the expert reads only the VLM's keys and values (as pi0's); the FAST logits read the
        whole LLM."""
        return VLAPolicy.unused_parameters(self) if self.fast is not None else super().unused_parameters()

    # ---- the VLM's side
    def _prompt(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The prefix's embeddings [B, P, H] and valid mask (images and prompt, the state tokens before the query), and
        the spatial readout (None without one; under knowledge insulation read from the tower's features detached, so
        the flow loss does not train the tower through it either)."""
        embeds, mask, spatial = self.prefix(batch, detach_readout=self.fast is not None)
        if not self.cfg.use_state:
            return embeds, mask, spatial
        if "state" not in batch:
            raise KeyError("pi05 with use_state needs the batch's 'state'")
        state = batch["state"].to(self.device).float()
        tokens = self.vlm.embed_tokens(encode_bins(state, self.cfg.state_bins) + self.state_start)
        real = batch["state_dim_mask"].to(self.device) if "state_dim_mask" in batch else torch.ones_like(state).bool()
        embeds = torch.cat([embeds[:, :-1], tokens.to(embeds.dtype), embeds[:, -1:]], dim=1)
        return embeds, torch.cat([mask[:, :-1], real.bool(), mask[:, -1:]], dim=1), spatial

    def _vlm(self, embeds: torch.Tensor, mask: torch.Tensor, tail: torch.Tensor | None = None,
             tail_valid: torch.Tensor | None = None) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
        """The VLM over the bidirectional prefix and an optional causal ``tail`` [B, L, H] after it (which the prefix
        does not see): (the prefix's per-layer keys and values, the hidden states [B, P + L, H])."""
        p = embeds.shape[1]
        if tail is not None:
            embeds, mask = torch.cat([embeds, tail], dim=1), torch.cat([mask, tail_valid], dim=1)
        idx = torch.arange(embeds.shape[1], device=self.device)
        new_block = ((idx == 0) | (idx >= p)).long()  # one prefix block, then one block per tail token
        with PrefixKV(self.vlm.decoder) as rec:
            hidden = self.vlm(embeds, mask, mask_4d=block_mask(mask, new_block))
        return [(k[:, :, :p], v[:, :, :p]) for k, v in rec.layers(self.expert.shape.head_dim)], hidden

    def _prefix(self, batch: Batch) -> Prefix:
        embeds, mask, spatial = self._prompt(batch)
        return self._vlm(embeds, mask)[0], mask, spatial

    # ---- the expert's side
    def _velocity(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor, kv: list, mask: torch.Tensor,
                  rope: tuple[torch.Tensor, torch.Tensor], spatial: torch.Tensor | None) -> torch.Tensor:
        tokens = with_readout(self.action_in(x), spatial)
        cond = self.time_mlp(sincos_embedding(t, self.expert.shape.hidden).to(tokens.dtype))
        return self.action_out(self.expert(tokens, kv, rope, mask, cond=cond)).float()

    def _state(self, batch: Batch) -> torch.Tensor:
        return torch.zeros(0)  # the state is in the prompt

    # ---- training
    def losses(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(flow loss, FAST loss, FAST token accuracy); the FAST ones are None without knowledge insulation."""
        embeds, pmask, spatial = self._prompt(batch)
        if self.fast is None:
            kv, _ = self._vlm(embeds, pmask)
            return self._flow_loss(batch, kv, pmask, spatial), None, None
        targets = fast_targets(self.fast, batch, self.cfg.fast.max_tokens).to(self.device)
        inputs = targets[:, :-1]
        tail = self.vlm.embed_tokens(inputs.clamp(min=0) + self.fast_start).to(embeds.dtype)
        kv, hidden = self._vlm(embeds, pmask, tail, inputs != IGNORE)
        logits = token_logits(self.vlm, hidden[:, pmask.shape[1] - 1:], self.fast_start, self.cfg.fast.vocab_size + 1)
        ce, acc = fast_loss(logits, targets)
        insulated = [(k.detach(), v.detach()) for k, v in kv]  # the expert's gradient stops here
        return self._flow_loss(batch, insulated, pmask, spatial), ce, acc

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        flow, ce, acc = self.losses(batch)
        if ce is None:
            return flow, {}
        return flow + self.cfg.fast_loss_weight * ce, {"flow_loss": flow.detach(), "fast_loss": ce.detach(),
                                                       "token_acc": acc}
