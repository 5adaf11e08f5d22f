"""Discrete-token policy (OpenVLA / RT-2 style): every action dim becomes one of ``n_bins`` reserved
tokens, the LLM predicts them one after another after the prompt.

Normalized actions (quantile statistics put q01..q99 at -1..1) are clipped to [-1, 1] and cut into
``n_bins`` equal bins; a token decodes to its bin's centre, so a round trip is exact to half a bin
(1 / n_bins). The chunk is ``horizon * action_dim`` tokens, step-major; padded dims and steps carry no
loss. Logits are taken over the action tokens only, and decoding is greedy with a KV cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from transformers import PreTrainedTokenizerBase

from ..models.tokenizer import action_token_ids, add_special_tokens
from ..models.vlm import new_cache, positions
from .base import PolicyConfig, VLAPolicy, register_policy
from .loss import Batch, masked_action_loss


@dataclass
class DiscreteConfig(PolicyConfig):
    """Discrete action tokens: each action dim of each step one of ``n_bins`` reserved tokens.

    Args:
        n_bins: bins (and reserved tokens) per action dim over the normalized range [-1, 1].
    """

    horizon: int = 1
    n_bins: int = 256


def encode_bins(actions: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Normalized actions -> bin indices in [0, n_bins)."""
    x = (actions.clamp(-1.0, 1.0) + 1.0) * (n_bins / 2.0)
    return x.floor().long().clamp(0, n_bins - 1)


def decode_bins(bins: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Bin indices -> the bins' centres in [-1, 1]."""
    return (bins.float() + 0.5) * (2.0 / n_bins) - 1.0


@register_policy
class DiscretePolicy(VLAPolicy):
    name = "discrete"
    config_class = DiscreteConfig
    uses_lm_head = True

    def __init__(self, cfg: DiscreteConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        self.n_bins = cfg.n_bins
        self.token_start = action_token_ids(tokenizer, cfg.n_bins)[0]

    @classmethod
    def prepare_tokenizer(cls, tokenizer: PreTrainedTokenizerBase, cfg: DiscreteConfig) -> PreTrainedTokenizerBase:
        return add_special_tokens(tokenizer, n_bins=cfg.n_bins)

    @property
    def num_tokens(self) -> int:
        return self.cfg.horizon * self.cfg.action_dim

    def head_modules(self) -> list:
        return []

    def _bin_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Logits over the action tokens only: hidden [..., H] -> [..., n_bins]."""
        head = self.vlm.llm.get_output_embeddings()
        w = head.weight[self.token_start:self.token_start + self.n_bins]
        b = head.bias[self.token_start:self.token_start + self.n_bins] if head.bias is not None else None
        return F.linear(hidden, w, b)

    @property
    def zero_bin(self) -> int:
        """The bin of 0, what PadDims writes into padded dims."""
        return int(encode_bins(torch.zeros(()), self.n_bins))

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        embeds, mask = self.prefix(batch)
        actions = batch["actions"].to(self.device)
        b, t, d = actions.shape
        bins = encode_bins(actions, self.n_bins)
        if "action_dim_mask" in batch:  # padded dims read as 0, in training inputs as when decoding
            bins = torch.where(batch["action_dim_mask"].to(self.device)[:, None, :], bins, self.zero_bin)
        bins = bins.reshape(b, t * d)
        act_embeds = self.vlm.embed_tokens(bins + self.token_start)
        seq = torch.cat([embeds, act_embeds[:, :-1]], dim=1)
        full_mask = torch.cat([mask, torch.ones_like(bins[:, :-1], dtype=torch.bool)], dim=1)
        hidden = self.vlm(seq, full_mask)[:, mask.shape[1] - 1:]
        logits = self._bin_logits(hidden).float()
        ce = F.cross_entropy(logits.reshape(-1, self.n_bins), bins.reshape(-1), reduction="none")
        loss = masked_action_loss(ce.reshape(b, t, d), batch)
        with torch.no_grad():
            acc = masked_action_loss((logits.argmax(-1) == bins).float().reshape(b, t, d), batch)
        return loss, {"token_acc": acc.detach()}

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        embeds, mask = self.prefix(batch)
        cache = new_cache(self.vlm.llm.config)
        hidden = self.vlm(embeds, mask, cache=cache)[:, -1:]
        pos = positions(mask)[:, -1:]
        out = []
        dims = batch["action_dim_mask"].to(self.device) if "action_dim_mask" in batch else None
        for k in range(self.num_tokens):
            tok = self._bin_logits(hidden[:, -1]).argmax(-1)
            if dims is not None:
                tok = torch.where(dims[:, k % self.cfg.action_dim], tok, self.zero_bin)
            out.append(tok)
            if k == self.num_tokens - 1:
                break
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
            pos = pos + 1
            hidden = self.vlm.decode_step(self.vlm.embed_tokens(tok + self.token_start)[:, None], mask, pos, cache)
        bins = torch.stack(out, dim=1).reshape(-1, self.cfg.horizon, self.cfg.action_dim)
        return decode_bins(bins, self.n_bins)
