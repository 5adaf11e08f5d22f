"""``predict`` replayed as one CUDA graph: a chunk's VLM forward and all its denoising steps in a single
launch, for a fixed batch layout (batch size, padded prompt length, views).

Kernel launches dominate the latency of a small policy at batch 1 (a 0.5B LLM and 10 DiT passes are
thousands of short kernels); replaying a captured graph removes the CPU from the loop. The starting
noise is drawn outside the graph (from the caller's generator) and copied in, so results match eager
``predict`` with the same noise. Policies with state that grows per call (MemoryVLA's memory, the
discrete policy's KV cache) are not captured.
"""

from __future__ import annotations

from typing import Any

import torch

from .base import VLAPolicy
from .loss import Batch

GRAPHABLE = ("cogact", "oft", "pi0")


class GraphedPredict:
    def __init__(self, policy: VLAPolicy, example: Batch, warmup: int = 3):
        if policy.name not in GRAPHABLE:
            raise ValueError(f"policy {policy.name!r} cannot be captured (only {', '.join(GRAPHABLE)})")
        if policy.device.type != "cuda":
            raise ValueError("CUDA graphs need the policy on a CUDA device")
        self.policy = policy
        dev = policy.device
        self.static: dict[str, Any] = {k: v.to(dev).clone() for k, v in example.items() if isinstance(v, torch.Tensor)}
        b = self.static["input_ids"].shape[0]
        self.noise = torch.zeros((b, policy.cfg.horizon, policy.cfg.action_dim), device=dev)
        policy.static_masks = True
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side), torch.no_grad():
            for _ in range(warmup):
                policy.predict(self.static, noise=self.noise)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), torch.no_grad():
            self.out = policy.predict(self.static, noise=self.noise)

    def matches(self, batch: Batch) -> bool:
        """Whether ``batch`` has the captured layout (same keys, shapes and dtypes)."""
        return all(k in batch and isinstance(batch[k], torch.Tensor) and batch[k].shape == v.shape
                   and batch[k].dtype == v.dtype for k, v in self.static.items())

    @torch.no_grad()
    def __call__(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        if not self.matches(batch):
            raise ValueError("the batch does not have the captured layout")
        for k, v in self.static.items():
            v.copy_(batch[k], non_blocking=True)
        self.noise.normal_(generator=generator)
        self.graph.replay()
        return self.out.clone()
