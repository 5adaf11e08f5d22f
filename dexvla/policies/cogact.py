"""CogACT: the VLM's cognition feature conditions a diffusion-transformer action head.

The prompt ends with the ``<|action|>`` query; its last hidden state is the cognition feature ``c``. A DiT
(:mod:`dexvla.models.dit`, sizes S/B/L) predicts the noise in a noisy chunk given ``c`` and the diffusion
step; training is DDPM (``diffusion_steps``, squared-cosine schedule, epsilon MSE) with each VLM forward
reused for ``repeated_diffusion_steps`` noise draws, inference is DDIM (``ddim_steps``) with
classifier-free guidance (``cfg_scale``; the condition is dropped with probability ``cfg_dropout`` in
training so the head learns the unconditional branch too). With ``readout_views`` (dexvla.policies.base) a
spatial readout of the image tokens is added to ``c``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from transformers import PreTrainedTokenizerBase

from ..models.diffusion import NoiseSchedule
from ..models.dit import DIT_SIZES, DiT, dit_config
from .base import PolicyConfig, VLAPolicy, register_policy, with_readout
from .loss import Batch, masked_action_loss


@dataclass
class CogACTConfig(PolicyConfig):
    """CogACT's head: a DiT denoising the chunk, conditioned on the ``<|action|>`` token's hidden state.

    Args:
        dit_size: the DiT preset: tiny (64 wide, 2 blocks) | S (384, 6) | B (768, 12) | L (1024, 24).
        diffusion_steps: DDPM training timesteps N (>= 1).
        noise_schedule: squaredcos_cap_v2 (cosine, Nichol & Dhariwal) | linear (betas 1e-4..0.02).
        ddim_steps: DDIM sampling steps at inference (>= 1).
        cfg_scale: classifier-free guidance scale at inference (1: no guidance).
        cfg_dropout: probability of dropping the condition in training, in [0, 1] (teaches the unconditional branch).
        repeated_diffusion_steps: noise draws per VLM forward in training (>= 1).
    """

    horizon: int = 16
    dit_size: str = "B"
    diffusion_steps: int = 100
    noise_schedule: str = "squaredcos_cap_v2"
    ddim_steps: int = 10
    cfg_scale: float = 1.5
    cfg_dropout: float = 0.1
    repeated_diffusion_steps: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dit_size not in DIT_SIZES:
            raise ValueError(f"model.dit_size: unknown DiT size {self.dit_size!r} (one of {', '.join(DIT_SIZES)})")
        if self.ddim_steps < 1 or self.diffusion_steps < 1:
            raise ValueError("model.ddim_steps and model.diffusion_steps must be >= 1")
        if self.repeated_diffusion_steps < 1:
            raise ValueError(f"model.repeated_diffusion_steps must be >= 1, got {self.repeated_diffusion_steps}")


@register_policy
class CogACTPolicy(VLAPolicy):
    name = "cogact"
    config_class = CogACTConfig
    readout_queries = True

    def __init__(self, cfg: CogACTConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        self.head = DiT(dit_config(cfg.dit_size, cfg.action_dim, cfg.horizon, self.vlm.hidden_size,
                                   class_dropout=cfg.cfg_dropout, memory_dim=self.memory_dim()))
        self.schedule = NoiseSchedule(cfg.diffusion_steps, cfg.noise_schedule)

    def memory_dim(self) -> int | None:
        """Width of the tokens the DiT cross-attends to (None: no cross-attention)."""
        return None

    def diffusion_loss(self, cond: torch.Tensor, batch: Batch, memory: torch.Tensor | None = None) -> torch.Tensor:
        """Epsilon-MSE of the head on ``repeated_diffusion_steps`` noise draws per sample."""
        actions = batch["actions"].to(self.device).float()
        r = self.cfg.repeated_diffusion_steps
        x0 = actions.repeat(r, 1, 1)
        cond = cond.repeat(r, 1)
        memory = memory.repeat(r, 1, 1) if memory is not None else None
        t = self.schedule.sample_timesteps(x0.shape[0], device=self.device)
        noise = torch.randn_like(x0)
        x_t = self.schedule.add_noise(x0, noise, t)
        eps = self.head(x_t.to(cond.dtype), t, cond, memory=memory).float()
        err = F.mse_loss(eps, noise, reduction="none").view(r, *actions.shape).mean(0)
        return masked_action_loss(err, batch)

    def sample(self, cond: torch.Tensor, memory: torch.Tensor | None = None,
               generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """DDIM-sample a chunk [B, T, D] for conditions ``cond`` [B, H] (with CFG when cfg_scale != 1)."""
        def denoise(x_t: torch.Tensor, t: torch.Tensor, drop: torch.Tensor) -> torch.Tensor:
            reps = x_t.shape[0] // cond.shape[0]
            mem = memory.repeat(reps, 1, 1) if memory is not None else None
            return self.head(x_t, t, cond.repeat(reps, 1), memory=mem, drop_cond=drop)

        shape = (cond.shape[0], self.cfg.horizon, self.cfg.action_dim)
        return self.schedule.ddim_sample(denoise, shape, steps=self.cfg.ddim_steps, generator=generator,
                                         device=self.device, dtype=cond.dtype, cfg_scale=self.cfg.cfg_scale,
                                         noise=noise)

    def cognition(self, batch: Batch) -> torch.Tensor:
        """The ``<|action|>`` token's last hidden state [B, H], plus the spatial readout when the policy has one."""
        hidden, _, spatial = self.encode(batch)
        return with_readout(hidden[:, -1], spatial)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        return self.diffusion_loss(self.cognition(batch), batch), {}

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        return self.sample(self.cognition(batch), generator=generator, noise=noise)
