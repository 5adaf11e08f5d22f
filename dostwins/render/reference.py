"""A PyTorch reference renderer, for checking the Warp rasterizer and as the CPU speed peer.

Projection, SH colours and tile intersection are gsplat's own PyTorch reference functions
(``gsplat.cuda._torch_impl``). gsplat's per-pixel compositing needs its CUDA extension, so the last
stage here composites each tile's depth-sorted gaussians with tensor ops under the same rules as
gsplat's CUDA rasterizer: pixel centres at +0.5, alpha = min(0.999, o exp(-sigma)), alpha < 1/255 and
sigma < 0 skipped, compositing stops before the transmittance reaches 1e-4. Float64 by default.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .raster import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE, Frames
from .splats import Splats


def render_reference(splats: Splats, viewmat: np.ndarray, K: np.ndarray, width: int, height: int,
                     background: tuple[float, float, float] = (0.0, 0.0, 0.0), near: float = 0.01,
                     far: float = 1e10, eps2d: float = 0.3, dtype: torch.dtype = torch.float64) -> Frames:
    """One view of world-frame ``splats``; ``viewmat`` is 4x4 world-to-camera (OpenCV frame), K is 3x3."""
    from gsplat.cuda import _torch_impl as G

    t = lambda a: torch.tensor(np.asarray(a), dtype=dtype)  # noqa: E731
    means, quats, scales = t(splats.means), t(splats.quats), t(splats.scales)
    opac, sh = t(splats.opacities), t(splats.sh)
    vm, Ks = t(viewmat)[None], t(K)[None]
    covars, _ = G._quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False)
    radii, means2d, depths, conics, _ = G._fully_fused_projection(
        means, covars, vm, Ks, width, height, eps2d=eps2d, near_plane=near, far_plane=far)
    radii = radii[0] * (opac >= ALPHA_MIN)[:, None]  # gsplat's CUDA projection drops these too
    means2d, depths, conics = means2d[0], depths[0], conics[0]
    campos = torch.linalg.inv(vm[0])[:3, 3]
    colors = G._spherical_harmonics(splats.sh_degree, means - campos, sh).clamp_min(-0.5) + 0.5
    tw, th = math.ceil(width / TILE), math.ceil(height / TILE)
    _, isect_ids, flatten_ids = G._isect_tiles(means2d[None], radii[None], depths[None], TILE, tw, th)
    offsets = G._isect_offset_encode(isect_ids, 1, tw, th).flatten().tolist() + [len(flatten_ids)]

    rgb = torch.zeros(height, width, 3, dtype=dtype)
    depth = torch.zeros(height, width, dtype=dtype)
    median = torch.zeros(height, width, dtype=dtype)
    alpha = torch.zeros(height, width, dtype=dtype)
    bg = t(background)
    for tile in range(tw * th):
        x0, y0 = (tile % tw) * TILE, (tile // tw) * TILE
        x1, y1 = min(x0 + TILE, width), min(y0 + TILE, height)
        ys, xs = torch.meshgrid(torch.arange(y0, y1), torch.arange(x0, x1), indexing="ij")
        ids = flatten_ids[offsets[tile]:offsets[tile + 1]].long()
        T_final = torch.ones(ys.shape, dtype=dtype)
        if len(ids):
            w, T_final, z = _composite(xs.to(dtype) + 0.5, ys.to(dtype) + 0.5, means2d[ids], conics[ids],
                                       opac[ids], depths[ids])
            rgb[y0:y1, x0:x1] = torch.einsum("hwm,mc->hwc", w, colors[ids])
            a = 1.0 - T_final
            depth[y0:y1, x0:x1] = torch.where(a > 1e-6, (w * depths[ids]).sum(-1) / a.clamp_min(1e-12), 0.0)
            median[y0:y1, x0:x1] = z
        rgb[y0:y1, x0:x1] += T_final[..., None] * bg
        alpha[y0:y1, x0:x1] = 1.0 - T_final
    f = lambda a: a.to(torch.float32).numpy()[None]  # noqa: E731
    return Frames(f(rgb), f(depth), f(median), f(alpha), len(flatten_ids))


def _composite(px: torch.Tensor, py: torch.Tensor, xy: torch.Tensor, conic: torch.Tensor, opac: torch.Tensor,
               depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel weights (h, w, m) of m depth-sorted gaussians, final transmittance and median depth."""
    dx = xy[:, 0] - px[..., None]
    dy = xy[:, 1] - py[..., None]
    sigma = 0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) + conic[:, 1] * dx * dy
    a = torch.clamp(opac * torch.exp(-sigma), max=ALPHA_MAX)
    a = torch.where((sigma >= 0) & (a >= ALPHA_MIN), a, 0.0)
    T_incl = torch.cumprod(1.0 - a, dim=-1)
    T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], dim=-1)
    live = T_incl > T_MIN  # once the transmittance would reach 1e-4 this and every later gaussian is out
    w = torch.where(live, a * T_excl, 0.0)
    T_final = torch.where(live, T_incl, 1.0).amin(dim=-1)
    crossed = live & (T_incl < 0.5) & (a > 0)
    first = torch.where(crossed.any(-1), crossed.to(torch.int8).argmax(-1), -1)
    z = torch.where(first >= 0, depth[first.clamp_min(0)], 0.0)
    return w, T_final, z
