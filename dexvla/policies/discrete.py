"""Discrete-token policy (OpenVLA / RT-2 style): the chunk becomes reserved action tokens that the LLM predicts
one after another after the prompt, in one of two ways (``action_tokenizer``):

- ``bins``: every action dim of every step is one of ``n_bins`` tokens. Normalized actions (quantile statistics
  put q01..q99 at -1..1) are clipped to [-1, 1] and cut into ``n_bins`` equal bins; a token decodes to its bin's
  centre, so a round trip is exact to half a bin (1 / n_bins). The chunk is ``horizon * action_dim`` tokens,
  step-major; padded dims and steps carry no loss. ``bins_order`` says which step comes first: ``forward`` (step 0,
  as RT-2 and OpenVLA) or ``reverse`` (the chunk's last step, then back to step 0: the tokens that say how far a
  relative chunk goes come first). On the pick_cube demo both orders did as well (bench/RESULTS.md).
- ``fast``: the chunk's FAST tokens (:mod:`dexvla.models.fast`: DCT, rounding, a BPE vocabulary fitted on the
  training data) and an end token: a variable-length sequence of at most ``fast.max_tokens``, with the
  next-token loss on every token of it. Only real dims are encoded and padded steps hold the last real step, so
  padding never changes a target. Decoding stops at the end token (or the length limit) and FAST-decodes what
  came, which always gives a chunk.

Logits are taken over the action tokens only, and decoding is greedy with a KV cache. With ``readout_views``
(dexvla.policies.base) a spatial readout of the image tokens is added to the input of every position an action
token is predicted at (the prompt's last token and each action token fed back), so the LLM's layers carry it to
each token as they do the tokens before, and to the hidden state the logits are read from. Added there alone it is
one bias over the action tokens, the same for every dim and step: on the pick_cube demo the policy then learned
each token from the ones before it and not where the cube is (bench/RESULTS.md, "The discrete policy").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from transformers import PreTrainedTokenizerBase

from ..models import fast as fast_tokens
from ..models.fast import FastConfig
from ..models.tokenizer import action_token_ids, add_special_tokens
from ..models.vlm import new_cache, positions
from .action_tokens import decode_fast, fast_loss, fast_targets, token_logits
from .base import PolicyConfig, VLAPolicy, register_policy, with_readout
from .loss import Batch, masked_action_loss

ACTION_TOKENIZERS = ("bins", "fast")
BINS_ORDERS = ("forward", "reverse")


@dataclass
class DiscreteConfig(PolicyConfig):
    """Discrete action tokens: each action dim of each step one of ``n_bins`` reserved tokens, or FAST tokens.

    Args:
        n_bins: bins (and reserved tokens) per action dim over the normalized range [-1, 1] (action_tokenizer bins).
        action_tokenizer: how a chunk becomes tokens: bins (horizon x action_dim tokens of n_bins each) | fast (a
            FAST sequence of at most fast.max_tokens and an end token; the vocabulary is fitted on the data once per
            training run and saved with the checkpoint as fast_tokenizer.json).
        fast: the FAST tokens' settings (dexvla.models.fast.FastConfig; used with action_tokenizer fast).
        bins_order: the order of a chunk's steps among its bin tokens (action_tokenizer bins): forward (step 0
            first) | reverse (the last step first, back to step 0).
    """

    horizon: int = 1
    n_bins: int = 256
    action_tokenizer: str = "bins"
    fast: FastConfig = field(default_factory=FastConfig)
    bins_order: str = "forward"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.action_tokenizer not in ACTION_TOKENIZERS:
            raise ValueError(f"model.action_tokenizer must be one of {', '.join(ACTION_TOKENIZERS)}, "
                             f"got {self.action_tokenizer!r}")
        if self.bins_order not in BINS_ORDERS:
            raise ValueError(f"model.bins_order must be one of {', '.join(BINS_ORDERS)}, got {self.bins_order!r}")
        if self.n_bins < 2:
            raise ValueError(f"model.n_bins must be >= 2, got {self.n_bins}")

    @property
    def action_tokens(self) -> int:
        """How many reserved action tokens the LLM needs: the bins, or the FAST vocabulary and its end token."""
        return self.fast.vocab_size + 1 if self.action_tokenizer == "fast" else self.n_bins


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
        self.n_tokens = cfg.action_tokens
        self.token_start = action_token_ids(tokenizer, self.n_tokens)[0]
        self.fast = None
        if cfg.action_tokenizer == "fast":
            self.fast = fast_tokens.required(tokenizer, cfg.fast, cfg.horizon, "model.action_tokenizer='fast'")

    @classmethod
    def prepare_tokenizer(cls, tokenizer: PreTrainedTokenizerBase, cfg: DiscreteConfig) -> PreTrainedTokenizerBase:
        return add_special_tokens(tokenizer, n_bins=cfg.action_tokens)

    @classmethod
    def fast_settings(cls, cfg: DiscreteConfig) -> FastConfig | None:
        return cfg.fast if cfg.action_tokenizer == "fast" else None

    @property
    def num_tokens(self) -> int:
        return self.cfg.horizon * self.cfg.action_dim

    def _bin_logits(self, hidden: torch.Tensor, spatial: torch.Tensor | None) -> torch.Tensor:
        """Logits over the action tokens only: hidden [B, ..., H] -> [B, ..., n_tokens], the spatial readout [B, H]
        (None: none) added to every position first."""
        return token_logits(self.vlm, with_readout(hidden, spatial), self.token_start, self.n_tokens)

    @staticmethod
    def _action_inputs(prompt: torch.Tensor, actions: torch.Tensor | None, spatial: torch.Tensor | None
                       ) -> torch.Tensor:
        """The input embeddings [B, L + A, H] of the prompt [B, L, H] then the action tokens fed back [B, A, H]
        (None: none yet), the spatial readout (None: none) added to every position an action token is predicted
        at: the prompt's last and every action token's."""
        tail = prompt[:, -1:] if actions is None else torch.cat([prompt[:, -1:], actions], dim=1)
        return torch.cat([prompt[:, :-1], with_readout(tail, spatial)], dim=1)

    def _ordered(self, steps: torch.Tensor) -> torch.Tensor:
        """[B, T, ...] per chunk step <-> in token order (``bins_order``; reversing twice is the identity)."""
        return steps.flip(1) if self.cfg.bins_order == "reverse" else steps

    @property
    def zero_bin(self) -> int:
        """The bin of 0, what PadDims writes into padded dims."""
        return int(encode_bins(torch.zeros(()), self.n_bins))

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        if self.fast is not None:
            return self._fast_forward(batch)
        embeds, mask, spatial = self.prefix(batch)
        actions = batch["actions"].to(self.device)
        b, t, d = actions.shape
        bins = encode_bins(actions, self.n_bins)
        if "action_dim_mask" in batch:  # padded dims read as 0, in training inputs as when decoding
            bins = torch.where(batch["action_dim_mask"].to(self.device)[:, None, :], bins, self.zero_bin)
        bins = self._ordered(bins).reshape(b, t * d)
        act_embeds = self.vlm.embed_tokens(bins + self.token_start)
        seq = self._action_inputs(embeds, act_embeds[:, :-1], spatial)
        full_mask = torch.cat([mask, torch.ones_like(bins[:, :-1], dtype=torch.bool)], dim=1)
        hidden = self.vlm(seq, full_mask)[:, mask.shape[1] - 1:]
        logits = self._bin_logits(hidden, spatial).float()
        ce = F.cross_entropy(logits.reshape(-1, self.n_bins), bins.reshape(-1), reduction="none")
        loss = masked_action_loss(self._ordered(ce.reshape(b, t, d)), batch)
        with torch.no_grad():
            acc = masked_action_loss(self._ordered((logits.argmax(-1) == bins).float().reshape(b, t, d)), batch)
        return loss, {"token_acc": acc.detach()}

    def _fast_forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """Next-token loss on the FAST sequence (and its end token) after the prompt."""
        embeds, mask, spatial = self.prefix(batch)
        targets = fast_targets(self.fast, batch, self.cfg.fast.max_tokens).to(self.device)
        inputs = self.vlm.embed_tokens(targets[:, :-1].clamp(min=0) + self.token_start)
        # after a row's end its inputs are filler: causal attention keeps them out of every real target's context
        seq = self._action_inputs(embeds, inputs, spatial)
        full_mask = torch.cat([mask, torch.ones(targets[:, :-1].shape, dtype=torch.bool, device=self.device)], dim=1)
        hidden = self.vlm(seq, full_mask)[:, mask.shape[1] - 1:]
        loss, acc = fast_loss(self._bin_logits(hidden, spatial), targets)
        return loss, {"token_acc": acc}

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        if self.fast is not None:
            return self._fast_predict(batch)
        embeds, mask, spatial = self.prefix(batch)
        cache = new_cache(self.vlm.llm.config)
        hidden = self.vlm(self._action_inputs(embeds, None, spatial), mask, cache=cache)[:, -1:]
        pos = positions(mask)[:, -1:]
        out = []
        dims = batch["action_dim_mask"].to(self.device) if "action_dim_mask" in batch else None
        for k in range(self.num_tokens):
            tok = self._bin_logits(hidden[:, -1], spatial).argmax(-1)
            if dims is not None:
                tok = torch.where(dims[:, k % self.cfg.action_dim], tok, self.zero_bin)
            out.append(tok)
            if k == self.num_tokens - 1:
                break
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
            pos = pos + 1
            step = with_readout(self.vlm.embed_tokens(tok + self.token_start)[:, None], spatial)
            hidden = self.vlm.decode_step(step, mask, pos, cache)
        bins = torch.stack(out, dim=1).reshape(-1, self.cfg.horizon, self.cfg.action_dim)
        return decode_bins(self._ordered(bins), self.n_bins)

    def _fast_predict(self, batch: Batch) -> torch.Tensor:
        """Greedy FAST tokens with the KV cache until every row gave its end token (or fast.max_tokens), decoded."""
        embeds, mask, spatial = self.prefix(batch)
        cache = new_cache(self.vlm.llm.config)
        hidden = self.vlm(self._action_inputs(embeds, None, spatial), mask, cache=cache)[:, -1:]
        pos = positions(mask)[:, -1:]
        end = self.fast.end_id
        done = torch.zeros(mask.shape[0], dtype=torch.bool, device=self.device)
        out = []
        for k in range(self.cfg.fast.max_tokens):
            tok = torch.where(done, end, self._bin_logits(hidden[:, -1], spatial).argmax(-1))
            out.append(tok)
            done = done | (tok == end)
            if k == self.cfg.fast.max_tokens - 1 or bool(done.all()):
                break
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
            pos = pos + 1
            step = with_readout(self.vlm.embed_tokens(tok + self.token_start)[:, None], spatial)
            hidden = self.vlm.decode_step(step, mask, pos, cache)
        dims = batch.get("action_dim_mask")
        return decode_fast(self.fast, torch.stack(out, dim=1), dims, self.cfg.action_dim).to(self.device)
