"""The rasterizer on CUDA: the same images as on the CPU, and gsplat's CUDA rasterizer's (GPU machine only).

Self-contained (no MuJoCo import), so it also runs where only Warp, torch and gsplat are installed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dostwins.render.raster import SplatRasterizer, Views
from dostwins.render.splats import Splats

pytestmark = pytest.mark.gpu

W, H = 72, 56
K = np.array([[80.0, 0.0, 35.7], [0.0, 78.0, 28.2], [0.0, 0.0, 1.0]])


def test_cuda_matches_the_cpu_and_gsplat():
    torch = pytest.importorskip("torch")
    gsplat = pytest.importorskip("gsplat")
    rng = np.random.default_rng(3)
    n = 3000
    s = Splats(rng.uniform([-1, -0.8, 2.0], [1, 0.8, 4.0], (n, 3)), rng.normal(size=(n, 4)),
               np.exp(rng.uniform(-4.0, -2.3, (n, 3))), rng.uniform(0.05, 0.99, n),
               rng.normal(scale=0.4, size=(n, 16, 3)))
    vm = np.eye(4)
    views = Views.from_viewmats(vm, K)
    cpu = SplatRasterizer(s, device="cpu").render(views, W, H)
    cuda = SplatRasterizer(s, device="cuda:0").render(views, W, H)
    assert cpu.alpha.mean() > 0.3
    np.testing.assert_allclose(cuda.rgb, cpu.rgb, atol=1e-4)
    np.testing.assert_allclose(cuda.alpha, cpu.alpha, atol=1e-4)
    t = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32, device="cuda")  # noqa: E731
    img, alpha, _ = gsplat.rasterization(t(s.means), t(s.quats), t(s.scales), t(s.opacities), t(s.sh), t(vm[None]),
                                         t(K[None]), W, H, sh_degree=3, packed=False)
    mse = float(np.mean((np.clip(cuda.rgb[0], 0, 1) - img[0].clamp(0, 1).cpu().numpy()) ** 2))
    assert 10 * math.log10(1 / max(mse, 1e-12)) >= 40.0
    np.testing.assert_allclose(cuda.alpha[0], alpha[0, ..., 0].cpu().numpy(), atol=1e-3)
