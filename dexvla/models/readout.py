"""Spatial readout: every image token read in place, so where something is in a view survives to the head.

Image tokens reach an action head through the LLM's attention, which must learn *which* patch to look at
before a position can be read off; a small model trained from scratch on few demos learns that slowly or
not at all (the end-to-end demo's OFT: the chunk did not change when another episode's images were swapped
in). The readout skips that search: each token of the vision tower's output [B, T, C] (T = views x patches)
is projected to ``dim`` features, the [B, T * dim] concatenation (token order = position, as the tower
emits them) goes through a two-layer MLP to the LLM's width, and the policy adds the result to the hidden
state of each of its action slots.

With a ``query_width``, the per-token features are scaled and shifted (FiLM) by a query vector before they
are flattened: the prompt's representation at its last position, so what is read can depend on the
instruction. Which of three buttons is pressed first is in the words' order, and an order-blind summary of
the words (their mean, as a FiLM-ed tower is given) cannot tell "red, then blue" from "blue, then red"; a
causal LLM's last position can. The modulation starts at the identity (zero-initialised).

Its weights grow with T (T x dim x width in the second projection), so it suits small towers and low
resolutions: siglip-tiny at 96 px with two views (72 tokens, dim 16, width 128) adds 0.17M parameters.
"""

from __future__ import annotations

import torch
from torch import nn


class SpatialReadout(nn.Module):
    def __init__(self, tokens: int, channels: int, dim: int, width: int, query_width: int = 0):
        """``tokens`` T and ``channels`` C of the tower's output; ``dim`` features kept per token; ``width``
        of the result (the LLM's hidden size); ``query_width``: width of the query that modulates the
        per-token features (0: none)."""
        super().__init__()
        self.tokens = tokens
        self.down = nn.Linear(channels, dim)
        self.mlp = nn.Sequential(nn.Linear(tokens * dim, width), nn.GELU(), nn.Linear(width, width))
        self.film = nn.Linear(query_width, 2 * dim) if query_width else None
        if self.film is not None:
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def forward(self, features: torch.Tensor, query: torch.Tensor | None = None) -> torch.Tensor:
        """[B, T, C] image features (and the [B, query_width] query, when built with one) -> [B, width]."""
        if features.shape[1] != self.tokens:
            raise ValueError(f"the readout was built for {self.tokens} image tokens a sample, got "
                             f"{features.shape[1]} (a different number of views or image size)")
        if (query is None) != (self.film is None):
            raise ValueError("the readout was built " + ("with a query and is given none" if query is None
                                                         else "without a query and is given one"))
        h = self.down(features)
        if self.film is not None:
            scale, shift = self.film(query.to(h.dtype)).chunk(2, dim=-1)
            h = h * (1 + scale[:, None]) + shift[:, None]
        return self.mlp(h.flatten(1))
