"""The projector from vision features to the LLM's embedding width.

``linear`` or ``mlp{N}x_gelu`` (N linear layers with GELU between them; ``mlp2x_gelu`` is the
LLaVA-style default)."""

from __future__ import annotations

import re

from torch import nn

PROJECTORS = ("linear", "mlp2x_gelu", "mlpNx_gelu")


def build_projector(kind: str, in_dim: int, out_dim: int) -> nn.Module:
    if kind == "linear":
        return nn.Linear(in_dim, out_dim)
    m = re.fullmatch(r"mlp(\d+)x_gelu", kind)
    if not m or int(m.group(1)) < 1:
        raise ValueError(f"projector {kind!r} is not 'linear' or 'mlp<N>x_gelu' (e.g. mlp2x_gelu)")
    layers: list[nn.Module] = [nn.Linear(in_dim, out_dim)]
    for _ in range(int(m.group(1)) - 1):
        layers += [nn.GELU(), nn.Linear(out_dim, out_dim)]
    return nn.Sequential(*layers)
