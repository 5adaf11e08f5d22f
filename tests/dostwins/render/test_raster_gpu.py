"""The rasterizer on CUDA: the same images as on the CPU, and gsplat's CUDA rasterizer's (GPU machine only)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dostwins.render.raster import SplatRasterizer, Views

from .test_raster import H, K, W, random_scene, viewmat

pytestmark = pytest.mark.gpu


def test_cuda_matches_the_cpu_and_gsplat():
    torch = pytest.importorskip("torch")
    gsplat = pytest.importorskip("gsplat")
    rng = np.random.default_rng(3)
    s = random_scene(rng, 3000, 3)
    vm = viewmat(np.array([0.2, -0.3, -0.4]), np.array([0.0, 0.0, 3.0]), up=(0, -1, 0))
    views = Views.from_viewmats(vm, K)
    cpu = SplatRasterizer(s, device="cpu").render(views, W, H)
    cuda = SplatRasterizer(s, device="cuda:0").render(views, W, H)
    np.testing.assert_allclose(cuda.rgb, cpu.rgb, atol=2e-3)
    np.testing.assert_allclose(cuda.alpha, cpu.alpha, atol=2e-3)
    t = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32, device="cuda")  # noqa: E731
    img, alpha, _ = gsplat.rasterization(t(s.means), t(s.quats), t(s.scales), t(s.opacities), t(s.sh), t(vm[None]),
                                         t(K[None]), W, H, sh_degree=3, packed=False)
    mse = float(np.mean((np.clip(cuda.rgb[0], 0, 1) - img[0].clamp(0, 1).cpu().numpy()) ** 2))
    assert 10 * math.log10(1 / max(mse, 1e-12)) >= 40.0
