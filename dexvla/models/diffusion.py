"""DDPM noise schedules and a DDIM sampler for diffusion action heads (CogACT style).

Conventions. ``t`` indexes the training schedule from 0 (least noise) to ``N - 1`` (most noise), with
``N = num_train_steps``. ``alphas_cumprod[t] = a_bar_t = prod_{s <= t} (1 - beta_s)`` and a noisy sample is
``x_t = sqrt(a_bar_t) x0 + sqrt(1 - a_bar_t) eps`` with ``eps ~ N(0, I)``. Models predict ``eps``.

    schedule = NoiseSchedule(100).to(device)
    # training
    t = schedule.sample_timesteps(len(actions), device=actions.device)
    noise = torch.randn_like(actions)
    loss = F.mse_loss(head(schedule.add_noise(actions, noise, t), t, cond), noise)
    # inference, with classifier-free guidance
    def denoise(x_t, t, drop_cond):
        reps = len(x_t) // len(cond)  # 2 when guided: rows [B:] are the unconditional copies
        return head(x_t, t, cond.repeat(reps, 1), drop_cond=drop_cond)
    actions = schedule.ddim_sample(denoise, (B, 16, 7), steps=10, cfg_scale=1.5)

The schedule is computed in float64 and kept in float32, whatever the surrounding model is cast to: the
buffers hold the float32 bit patterns as int32, which ``Module.to(dtype)`` / ``.half()`` leave alone while
still moving them between devices. (In bfloat16, ``a_bar`` near 1 would round to exactly 1, and
``sqrt(1 - a_bar)`` to 0.) All schedule arithmetic runs in float32, also inside ``torch.autocast``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

SCHEDULE_KINDS = ("squaredcos_cap_v2", "linear")

Denoiser = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``model_fn(x_t [N, ...], t long[N], drop_cond bool[N]) -> predicted eps [N, ...]``.

``drop_cond[i]`` asks for the unconditional prediction of row ``i`` (the learned null condition).
"""


def make_betas(kind: str, num_train_steps: int) -> torch.Tensor:
    """Per-step noise variances ``beta[N]`` in float64.

    ``"squaredcos_cap_v2"``: the cosine schedule of Nichol & Dhariwal (2021), ``a_bar(s) = cos²((s + 0.008) /
    1.008 · π/2)`` sampled at ``s = t / N``, betas capped at 0.999 (so the last ``a_bar`` is near 0).
    ``"linear"``: betas evenly from 1e-4 to 0.02 (Ho et al. 2020). That range was made for N = 1000; with
    fewer steps the last ``a_bar`` stays well above 0 (0.37 for N = 100), so prefer the cosine schedule there.
    """
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
    if kind == "linear":
        return torch.linspace(1e-4, 0.02, num_train_steps, dtype=torch.float64)
    if kind == "squaredcos_cap_v2":
        s = torch.arange(num_train_steps + 1, dtype=torch.float64) / num_train_steps
        a_bar = torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
        return (1 - a_bar[1:] / a_bar[:-1]).clamp(max=0.999)
    raise ValueError(f"unknown schedule kind {kind!r}; expected one of {SCHEDULE_KINDS}")


class NoiseSchedule(nn.Module):
    """A discrete DDPM schedule with ``num_train_steps`` steps: noising for training, DDIM for sampling.

    A module so that it follows its model across devices (``model.to("cuda")``); it has no parameters and
    adds nothing to the state dict (the schedule is rebuilt from ``num_train_steps`` and ``kind``).
    """

    def __init__(self, num_train_steps: int = 100, kind: str = "squaredcos_cap_v2"):
        super().__init__()
        betas = make_betas(kind, num_train_steps)
        alphas_cumprod = torch.cumprod(1 - betas, dim=0)
        self.num_train_steps = num_train_steps
        self.kind = kind
        # float32 bit patterns in int32 buffers: moved by .to(device), never rounded by .to(dtype)
        self.register_buffer("_betas_bits", betas.float().view(torch.int32), persistent=False)
        self.register_buffer("_alphas_cumprod_bits", alphas_cumprod.float().view(torch.int32), persistent=False)

    @property
    def betas(self) -> torch.Tensor:
        """``beta_t``, float32 [N], on the schedule's device."""
        return self._betas_bits.view(torch.float32)

    @property
    def alphas_cumprod(self) -> torch.Tensor:
        """``a_bar_t``, float32 [N], decreasing from about 1 (t = 0) towards 0 (t = N - 1)."""
        return self._alphas_cumprod_bits.view(torch.float32)

    def extra_repr(self) -> str:
        return f"num_train_steps={self.num_train_steps}, kind={self.kind!r}"

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(a_bar_t) x0 + sqrt(1 - a_bar_t) noise`` for ``x0, noise [B, ...]`` and ``t long[B]``.

        Computed in float32 (autocast does not touch these element-wise ops); returned in ``x0``'s dtype.
        """
        if t.shape != x0.shape[:1]:
            raise ValueError(f"t must have shape [{x0.shape[0]}], got {list(t.shape)}")
        a_bar = self.alphas_cumprod.to(x0.device)[t].view(-1, *([1] * (x0.dim() - 1)))
        x_t = a_bar.sqrt() * x0.float() + (1 - a_bar).sqrt() * noise.float()
        return x_t.to(x0.dtype)

    def sample_timesteps(self, batch: int, generator: torch.Generator | None = None,
                         device: torch.device | str | None = None) -> torch.Tensor:
        """Training timesteps, uniform over ``[0, num_train_steps)``: long[batch].

        ``device`` defaults to the schedule's; ``generator`` (optional) must live on that device.
        """
        device = self.alphas_cumprod.device if device is None else device
        return torch.randint(0, self.num_train_steps, (batch,), generator=generator, device=device)

    def ddim_timesteps(self, steps: int) -> torch.Tensor:
        """The ``steps`` training timesteps DDIM visits, from most to least noise: long[steps], on CPU.

        "Trailing" spacing (Lin et al. 2024, "Common Diffusion Noise Schedules and Sample Steps are Flawed"):
        ``t_i = floor(N (steps - i) / steps) - 1``, so sampling starts at the last training step ``N - 1``,
        whose ``a_bar`` is near 0 and matches the pure-noise start; e.g. N = 100, steps = 10 gives
        99, 89, ..., 9. ("Leading" spacing would start at 90 and never see the noisiest tenth of training.)
        """
        if not 1 <= steps <= self.num_train_steps:
            raise ValueError(f"steps must be in [1, {self.num_train_steps}], got {steps}")
        n = self.num_train_steps
        return torch.tensor([n * (steps - i) // steps - 1 for i in range(steps)], dtype=torch.long)

    @torch.no_grad()
    def ddim_sample(self, model_fn: Denoiser, shape: Sequence[int], steps: int = 10,
                    generator: torch.Generator | None = None, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32, cfg_scale: float = 1.0, eta: float = 0.0,
                    clip_x0: float | None = 1.0, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Draw ``x0 [shape]`` with DDIM (Song et al. 2021) over ``ddim_timesteps(steps)``; float32.

        Starts from ``x ~ N(0, I)`` (drawn with ``generator``, which must live on ``device``; ``device``
        defaults to the schedule's). At each timestep ``t`` with next timestep ``s`` (``a_bar_s = 1`` after
        the last one, so the final step returns the predicted ``x0``):

            x0_hat = (x - sqrt(1 - a_bar_t) eps) / sqrt(a_bar_t), clipped to [-clip_x0, clip_x0]
            sigma  = eta · sqrt((1 - a_bar_s) / (1 - a_bar_t) · (1 - a_bar_t / a_bar_s))
            x      = sqrt(a_bar_s) x0_hat + sqrt(1 - a_bar_s - sigma²) eps + sigma z

        ``eta = 0`` is deterministic DDIM; ``eta = 1`` matches DDPM's ancestral noise. When clipping changes
        ``x0_hat``, ``eps`` is recomputed from it so the update stays consistent. ``clip_x0=None`` disables
        clipping (actions normalized to about [-1, 1] want the default). ``noise`` gives the starting ``x``
        instead of drawing it (replaying a captured CUDA graph).

        ``model_fn(x_t, t, drop_cond)`` (see ``Denoiser``) gets ``x_t`` in ``dtype`` and ``t`` as long[N].
        Without guidance (``cfg_scale == 1``) it is called once per step on the B rows, ``drop_cond`` all
        False. With guidance, once per step on 2B rows: rows ``[:B]`` conditional, rows ``[B:]`` the same
        samples with ``drop_cond`` True, combined as ``eps_u + cfg_scale (eps_c - eps_u)``.
        """
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        device = self.alphas_cumprod.device if device is None else torch.device(device)
        a_bar = self.alphas_cumprod.to(device)
        batch = shape[0]
        guided = cfg_scale != 1.0
        drop_cond = torch.zeros(batch, dtype=torch.bool, device=device)
        if guided:
            drop_cond = torch.cat([drop_cond, ~drop_cond])

        if noise is None:
            x = torch.randn(tuple(shape), generator=generator, device=device, dtype=torch.float32)
        elif tuple(noise.shape) != tuple(shape):
            raise ValueError(f"noise has shape {tuple(noise.shape)}, the sample {tuple(shape)}")
        else:
            x = noise.to(device=device, dtype=torch.float32)
        timesteps = self.ddim_timesteps(steps).tolist()
        for i, t in enumerate(timesteps):
            a_t = a_bar[t]
            a_s = a_bar[timesteps[i + 1]] if i + 1 < len(timesteps) else a_bar.new_ones(())
            t_batch = torch.full((len(drop_cond),), t, dtype=torch.long, device=device)
            x_in = torch.cat([x, x]) if guided else x
            eps = model_fn(x_in.to(dtype), t_batch, drop_cond).float()
            if guided:
                eps_c, eps_u = eps.chunk(2)
                eps = eps_u + cfg_scale * (eps_c - eps_u)

            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
            if clip_x0 is not None:
                x0 = x0.clamp(-clip_x0, clip_x0)
                eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
            sigma = eta * ((1 - a_s) / (1 - a_t) * (1 - a_t / a_s)).sqrt()
            x = a_s.sqrt() * x0 + (1 - a_s - sigma**2).clamp(min=0).sqrt() * eps
            if eta > 0:
                x = x + sigma * torch.randn(x.shape, generator=generator, device=device, dtype=torch.float32)
        return x
