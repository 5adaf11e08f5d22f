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


def test_cuda_draws_surfels_and_gouraud_triangles_as_the_cpu_does():
    """Surfels z-buffered by their planes, clip lines and Gouraud colours: the per-pixel CUDA kernel gives the CPU's
    image (one triangle cut along its edges with coloured corners, a disk behind it, a gaussian in front)."""
    from dostwins.geometry import axis_angle_quat
    from dostwins.render.lighting import LIGHT_FIELDS, Gouraud
    from dostwins.render.splats import matrix_quats
    from dostwins.render.surfels import barycentric_gradients, cut_edges, triangle_surfels
    from dostwins.render.tessellation import Triangles

    points = np.array([[-0.5, -0.3, 2.0], [0.1, 0.4, 2.6], [0.5, -0.35, 2.3]])
    tri = Triangles(points, np.tile([0.0, 0.0, -1.0], (3, 1)), np.array([[0, 1, 2]]), None)
    one = triangle_surfels(tri, 10.0)
    face = axis_angle_quat(np.array([1.0, 0.0, 0.0]), math.pi)
    s = Splats.from_rgb(np.r_[one.means, [[0.1, 0.0, 2.4], [0.0, 0.0, 1.8]]],
                        np.r_[matrix_quats(one.axes), [face, face]],
                        np.r_[one.scales, [[0.5, 0.4, 1e-4], [0.05, 0.05, 0.05]]], [1.0, 1.0, 0.5],
                        [[1.0, 1.0, 1.0], [0.2, 0.3, 0.9], [0.0, 1.0, 0.0]])
    g = Gouraud(np.zeros(3, int), points, tri.normals, np.eye(3), np.zeros((3, 3)),
                np.r_[tri.faces[one.triangle], [[-1, -1, -1]] * 2], np.r_[one.bary[:, 1:], np.zeros((2, 2))],
                np.r_[barycentric_gradients(points, tri.faces)[one.triangle], np.zeros((2, 2, 3))],
                np.r_[cut_edges(tri) @ np.array([1, 2, 4]), [0, 0]])
    views = Views.from_viewmats(np.eye(4), K)
    frames = []
    for device in ("cpu", "cuda:0"):
        r = SplatRasterizer(s, device=device, surfels=np.array([True, True, False]), gouraud=g, cull_back=True)
        r.set_light_rows(np.zeros((0, LIGHT_FIELDS)), 1.0)
        frames.append(r.render(views, W, H, background=(0.1, 0.1, 0.1)))
    cpu, cuda = frames
    assert cpu.alpha.mean() > 0.15, cpu.alpha.mean()
    np.testing.assert_allclose(cuda.rgb, cpu.rgb, atol=1e-4)
    np.testing.assert_allclose(cuda.depth, cpu.depth, atol=1e-4)
