"""Spatial readout: every image token read in place, so where something is in a view survives to the head.

Image tokens reach an action head through the LLM's attention, which must learn *which* patch to look at
before a position can be read off; a small model trained from scratch on few demos learns that slowly or
not at all (the end-to-end demo's OFT: the chunk did not change when another episode's images were swapped
in). The readout skips that search: each token of the vision tower's output [B, T, C] (T = views x patches)
is projected to ``dim`` features, the [B, T * dim] concatenation (token order = position, as the tower
emits them) goes through a two-layer MLP to the LLM's width, and the policy adds the result to the hidden
state of each of its action slots.

Its weights grow with T (T x dim x width in the second projection), so it suits small towers and low
resolutions: siglip-tiny at 96 px with two views (72 tokens, dim 16, width 128) adds 0.17M parameters.
"""

from __future__ import annotations

import torch
from torch import nn


class SpatialReadout(nn.Module):
    def __init__(self, tokens: int, channels: int, dim: int, width: int):
        """``tokens`` T and ``channels`` C of the tower's output; ``dim`` features kept per token; ``width``
        of the result (the LLM's hidden size)."""
        super().__init__()
        self.tokens = tokens
        self.down = nn.Linear(channels, dim)
        self.mlp = nn.Sequential(nn.Linear(tokens * dim, width), nn.GELU(), nn.Linear(width, width))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """[B, T, C] image features -> [B, width]."""
        if features.shape[1] != self.tokens:
            raise ValueError(f"the readout was built for {self.tokens} image tokens a sample, got "
                             f"{features.shape[1]} (a different number of views or image size)")
        return self.mlp(self.down(features).flatten(1))
