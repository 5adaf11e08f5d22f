"""Regional compilation: every repeated block of a policy (vision layers, LLM layers, head blocks) goes
through ``torch.compile`` on its own, in place.

Compiling blocks rather than the whole policy keeps the data-dependent parts (image-token splicing,
masks, the diffusion sampler's draws) eager, compiles one graph per block class (the layers of a tower
share it), and fuses each block's elementwise work (norms, rotary embeddings, activations, residuals)
into a few kernels in forward and backward. ``nn.Module.compile`` keeps parameter names, so checkpoints
written from a compiled policy load into an eager one.
"""

from __future__ import annotations

import torch
from torch import nn


def wants_compile(mode: str, device: torch.device, sharded: bool = False) -> bool:
    """Whether ``trainer.compile`` = ``mode`` compiles on ``device``. auto: on CUDA, and not when FSDP shards
    the blocks (``sharded``: its hooks run inside each block's call; "blocks" still asks for it there);
    never on the CPU, where compiling takes longer than the short runs made there."""
    return mode == "blocks" or (mode == "auto" and device.type == "cuda" and not sharded)


def compile_blocks(policy: nn.Module) -> int:
    """Compile each of ``policy.blocks()`` in place; returns how many were compiled."""
    blocks = policy.blocks()
    for block in blocks:
        block.compile()
    return len(blocks)
