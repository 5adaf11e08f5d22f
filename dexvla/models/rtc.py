"""Real-time chunking for flow policies: the next chunk inpainted, inside the sampler, from the part of the
previous chunk that is still executing.

While a chunk is computed the robot keeps executing the previous one. The new chunk's first ``delay`` actions
are therefore fixed already (they are the previous chunk's), and the actions after them should continue it.
The sampler is guided towards the previous chunk's remaining actions with a soft mask (:func:`soft_mask`):
weight 1 on the first ``delay`` steps, decaying exponentially over the rest of the overlap, 0 after it. At each
Euler step the denoised estimate ``x0 = x - t v(x, t)`` (t = 1 noise, t = 0 data, as :mod:`dexvla.models.flow`)
is compared with the target; the vector-Jacobian product of the weighted error through ``x0`` corrects the
velocity with the weight ``min(beta, (1 - tau) / (tau r^2))``, ``tau = 1 - t``, ``r^2 = (1 - tau)^2 / (tau^2 +
(1 - tau)^2)``: pseudo-inverse guidance as the real-time chunking method defines it. Without a prefix (all
weights 0) the sampler is plain Euler integration.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

MAX_GUIDANCE = 5.0  # beta: the guidance weight's cap (the method's default)


def soft_mask(horizon: int, delay: int, overlap: int) -> torch.Tensor:
    """float32 [horizon]: 1 on the first ``delay`` steps (executed while the chunk is computed), then
    ``c (e^c - 1) / (e - 1)`` with ``c`` falling linearly towards 0 over the steps up to ``overlap`` (the previous
    chunk's actions that overlap the new one), 0 from ``overlap`` on."""
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"real-time chunking needs 0 <= delay <= overlap <= horizon, got delay {delay}, overlap "
                         f"{overlap}, horizon {horizon}")
    w = torch.zeros(horizon)
    w[:delay] = 1.0
    span = overlap - delay
    for k, i in enumerate(range(delay, overlap)):
        c = (span - k) / (span + 1)
        w[i] = c * math.expm1(c) / math.expm1(1.0)
    return w


def guidance_weight(t: float, max_guidance: float = MAX_GUIDANCE) -> float:
    """The correction's weight at flow time ``t`` (1 noise .. 0 data), capped at ``max_guidance``."""
    tau = 1.0 - t
    if tau <= 0.0:
        return max_guidance
    if tau >= 1.0:
        return 0.0
    r2 = (1.0 - tau) ** 2 / (tau ** 2 + (1.0 - tau) ** 2)
    return min(max_guidance, (1.0 - tau) / (tau * r2))


def guided_euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor,
                        steps: int, target: torch.Tensor, weights: torch.Tensor,
                        max_guidance: float = MAX_GUIDANCE) -> torch.Tensor:
    """Integrate ``velocity(x, t)`` from t = 1 (``noise`` [B, T, D]) to 0 in ``steps`` Euler steps, each guided
    towards ``target`` [B, T, D] where ``weights`` (broadcast to [B, T, D]: the soft mask, times the real dims)
    are above 0. ``velocity`` must be differentiable in ``x``; it runs with gradients on (one vector-Jacobian
    product per step), whatever the caller's grad mode."""
    if steps < 1:
        raise ValueError(f"flow steps must be >= 1, got {steps}")
    weights = torch.broadcast_to(weights.to(noise.device, torch.float32), noise.shape)
    target = target.to(noise.device, torch.float32)
    x, dt = noise.float(), -1.0 / steps
    for i in range(steps):
        t = 1.0 + i * dt
        tt = torch.full((x.shape[0],), t, device=x.device, dtype=torch.float32)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity(xg, tt).float()
            x0 = xg - t * v
            (g,) = torch.autograd.grad(x0, xg, grad_outputs=(target - x0) * weights)
        x = x + dt * (v.detach() - guidance_weight(t, max_guidance) * g)
    return x
