"""Attention kernels for the shapes of the CogACT-0.5B training step, forward + backward, per SDPA backend.

    python3 bench/sdpa_backends.py     (on the GPU machine)

Shapes at batch 128: a Qwen2.5-0.5B layer (14 query heads, 2 key/value heads, 217 tokens, head dim 64) with a
left-padding mask and plain causal, a SigLIP-base layer (12 heads, 196 tokens, no mask) and a DiT-B block
(512 rows of 16 tokens). Each backend is tried with keys/values repeated per head and, where the head counts
differ, as grouped-query attention (``enable_gqa``); unsupported combinations print n/a.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

DEV = "cuda"
BACKENDS = (SDPBackend.CUDNN_ATTENTION, SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION)


def ms_per_call(fn, reps: int = 20) -> float:  # noqa: ANN001
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps * 1e3


def case(name: str, b: int, heads: int, kv_heads: int, n: int, d: int, mask_kind: str) -> None:
    def rand(h: int) -> torch.Tensor:
        return torch.randn(b, h, n, d, device=DEV, dtype=torch.bfloat16, requires_grad=True)

    q, k, v = rand(heads), rand(kv_heads), rand(kv_heads)
    mask, causal = None, mask_kind == "causal"
    if mask_kind == "padding":  # left padding of 0..7 tokens, causal, every token sees itself
        valid = torch.arange(n, device=DEV)[None] >= (torch.arange(b, device=DEV) % 8)[:, None]
        allowed = torch.ones(n, n, dtype=torch.bool, device=DEV).tril()[None] & valid[:, None, :]
        allowed |= torch.eye(n, dtype=torch.bool, device=DEV)
        mask = torch.where(allowed, 0.0, float("-inf")).to(torch.bfloat16)[:, None]
    grad = torch.randn(b, heads, n, d, device=DEV, dtype=torch.bfloat16)
    for backend in BACKENDS:
        for gqa in (False, True) if kv_heads != heads else (False,):
            rep = 1 if gqa else heads // kv_heads
            kk, vv = k.repeat_interleave(rep, 1), v.repeat_interleave(rep, 1)

            def step() -> None:
                with sdpa_kernel([backend]):
                    out = F.scaled_dot_product_attention(q, kk, vv, attn_mask=mask, is_causal=causal, enable_gqa=gqa)
                    out.backward(grad, retain_graph=True)

            try:
                result = f"{ms_per_call(step):.3f} ms"
            except RuntimeError as e:
                result = f"n/a ({str(e).splitlines()[0][:60]})"
            print(f"{name:10s} {mask_kind:8s} {backend.name:20s} gqa={gqa!s:5s} fwd+bwd {result}", flush=True)


def main() -> None:
    print(torch.cuda.get_device_name())
    case("qwen-layer", 128, 14, 2, 217, 64, "padding")
    case("qwen-layer", 128, 14, 2, 217, 64, "causal")
    case("siglip", 128, 12, 12, 196, 64, "none")
    case("dit", 512, 12, 12, 16, 64, "none")


if __name__ == "__main__":
    main()
