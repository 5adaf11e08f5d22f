"""Surfels in the rasterizer: opaque disks with a hard edge, kept per pixel by their plane's depth there (a
z-buffer, as OpenGL draws triangles), gaussians composited over them, Gouraud colours interpolated across their
triangle and clip lines along its edges; both compositing kernels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dostwins.geometry import axis_angle_quat
from dostwins.render.lighting import LIGHT_FIELDS, Gouraud
from dostwins.render.raster import SplatRasterizer, Views
from dostwins.render.splats import Splats, matrix_quats, quat_matrices
from dostwins.render.surfels import barycentric_gradients, cut_edges, triangle_surfels
from dostwins.render.tessellation import Triangles

W, H = 80, 64
K = np.array([[200.0, 0.0, 40.3], [0.0, 196.0, 31.6], [0.0, 0.0, 1.0]])
VIEWS = Views.from_viewmats(np.eye(4), K)
RED, GREEN, BLUE, GREY = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.2, 0.2, 0.2)


def _rays() -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)


def _disk_hits(centre, quat, semi) -> np.ndarray:
    """(H, W) depth along each pixel's ray (unit z) where it meets the disk, inf where it misses."""
    R = quat_matrices(np.asarray(quat, float))
    d = _rays()
    t = np.dot(R[:, 2], centre) / (d @ R[:, 2])
    local = (d * t[..., None] - centre) @ R
    inside = (local[..., 0] / semi[0]) ** 2 + (local[..., 1] / semi[1]) ** 2 <= 1.0
    return np.where(inside & (t > 0), t, np.inf)


@pytest.mark.parametrize("per_pixel", [False, True])
def test_the_nearest_plane_at_each_pixel_wins_with_a_hard_edge(per_pixel):
    """A disk facing the camera at 2 m and a steeply tilted one centred behind it (2.01 m) whose plane comes nearer
    on its left: each pixel shows the disk nearest there, in its exact colour (no blend at the edges), the tilted
    one in front wherever its plane is nearer, though its centre is behind."""
    face = axis_angle_quat(np.array([1.0, 0.0, 0.0]), math.pi)  # normal (local z) towards the camera
    tilt = axis_angle_quat(np.array([0.0, 1.0, 0.0]), math.pi - 1.0)
    centres = np.array([[0.0, 0.0, 2.0], [0.03, 0.01, 2.01]])
    semi = np.array([[0.16, 0.11], [0.15, 0.09]])
    s = Splats.from_rgb(centres, np.stack([face, tilt]), np.c_[semi, [1e-4, 1e-4]], [1.0, 1.0], [RED, GREEN])
    f = SplatRasterizer(s, device="cpu", per_pixel=per_pixel, surfels=np.ones(2, bool), cull_back=True).render(
        VIEWS, W, H, background=GREY)
    a, b = _disk_hits(centres[0], face, semi[0]), _disk_hits(centres[1], tilt, semi[1])
    want = np.where((b < a)[..., None], GREEN, np.where(np.isfinite(a)[..., None], RED, GREY))
    want = np.where((np.isinf(a) & np.isfinite(b))[..., None], GREEN, want)
    rgb = f.rgb[0]
    colours = np.array([RED, GREEN, GREY])
    assert np.abs(rgb[:, :, None] - colours).max(axis=-1).min(axis=-1).max() < 1e-5  # hard edges only
    wrong = np.abs(rgb - want).max(axis=-1) > 1e-3
    assert wrong.mean() < 0.005, wrong.mean()  # the footprint is the disk's affine image: off at a few edge pixels
    ahead = (b < a) & np.isfinite(a)  # the tilted disk in front of the facing one
    assert ahead.sum() > 100 and np.mean(np.abs(rgb[ahead] - GREEN).max(axis=-1) < 1e-3) > 0.9
    behind = np.isfinite(a) & (b > a) & np.isfinite(b)
    assert behind.sum() > 100 and np.mean(np.abs(rgb[behind] - RED).max(axis=-1) < 1e-3) > 0.9
    np.testing.assert_allclose(f.depth[0][np.isfinite(a) & ~ahead & ~wrong], a[np.isfinite(a) & ~ahead & ~wrong],
                               rtol=1e-4)


@pytest.mark.parametrize("per_pixel", [False, True])
def test_gaussians_in_front_composite_over_a_surfel_and_those_behind_are_hidden(per_pixel):
    face = axis_angle_quat(np.array([1.0, 0.0, 0.0]), math.pi)
    s = Splats.from_rgb([[0.0, 0.0, 2.0], [0.0, 0.0, 1.5], [0.2, 0.1, 3.0]], np.stack([face] * 3),
                        [[0.5, 0.5, 1e-4], [0.03, 0.03, 0.03], [0.05, 0.05, 0.05]], [1.0, 0.5, 0.9],
                        [RED, GREEN, BLUE])
    f = SplatRasterizer(s, device="cpu", per_pixel=per_pixel, surfels=np.array([True, False, False])).render(
        VIEWS, W, H, background=GREY)
    cx, cy = K[0, 2], K[1, 2]
    u = int(cx - 0.5 + 0.5)  # the pixel whose centre is nearest the gaussian's centre
    front = f.rgb[0, int(cy), u]
    np.testing.assert_allclose(front, [0.5, 0.5, 0.0], atol=0.02)  # half green over red
    ub, vb = int(K[0, 0] * 0.2 / 3.0 + cx), int(K[1, 1] * 0.1 / 3.0 + cy)
    np.testing.assert_allclose(f.rgb[0, vb, ub], RED, atol=1e-5)  # the gaussian behind is hidden
    assert f.depth[0, vb, ub] == pytest.approx(2.0, rel=1e-4)


def _one_triangle(points: np.ndarray, colours: np.ndarray, cut: bool) -> tuple[SplatRasterizer, Triangles]:
    tri = Triangles(points, np.tile([0.0, 0.0, -1.0], (3, 1)), np.array([[0, 1, 2]]), None)
    s = triangle_surfels(tri, 10.0)  # one surfel: the triangle's Steiner ellipse
    assert len(s) == 1
    cuts = cut_edges(tri) @ np.array([1, 2, 4]) if cut else np.zeros(1, int)
    g = Gouraud(np.zeros(3, int), points, tri.normals, colours, np.zeros((3, 3)), tri.faces[s.triangle],
                s.bary[:, 1:], barycentric_gradients(points, tri.faces)[s.triangle], cuts)
    splats = Splats.from_rgb(s.means, matrix_quats(s.axes), s.scales, [1.0], [[1.0, 1.0, 1.0]])
    r = SplatRasterizer(splats, device="cpu", surfels=np.ones(1, bool), gouraud=g, cull_back=True)
    r.set_light_rows(np.zeros((0, LIGHT_FIELDS)), 1.0)  # ambient light only: the vertices keep their colours
    return r, tri


@pytest.mark.parametrize("per_pixel", [False, True])
def test_a_cut_surfel_is_its_triangle_with_the_triangles_gouraud_colours(per_pixel):
    """One surfel on a tilted triangle with red, green and blue corners, cut along its three edges: exactly the
    pixels whose rays meet the triangle, each the colours interpolated where the ray meets it; uncut, its ellipse
    covers more."""
    # counter-clockwise as the camera sees it (its normal towards the camera)
    points = np.array([[-0.5, -0.3, 2.0], [0.1, 0.4, 2.6], [0.5, -0.35, 2.3]])
    colours = np.array([RED, GREEN, BLUE])
    d = _rays().reshape(-1, 3)
    a, b, c = points
    n = np.cross(b - a, c - a)
    t = (n @ a) / (d @ n)
    p = d * t[:, None]
    w = np.stack([np.cross(c - b, p - b) @ n, np.cross(a - c, p - c) @ n, np.cross(b - a, p - a) @ n], 1) / (n @ n)
    inside = (w >= 0).all(axis=1).reshape(H, W)
    want = (w @ colours).reshape(H, W, 3)
    r, _ = _one_triangle(points, colours, cut=True)
    r.per_pixel = per_pixel
    f = r.render(VIEWS, W, H, background=GREY)
    drawn = f.alpha[0] > 0.5
    assert inside.sum() > 500 and np.array_equal(drawn, inside)
    np.testing.assert_allclose(f.rgb[0][inside], want[inside], atol=2e-3)
    uncut, _ = _one_triangle(points, colours, cut=False)
    uncut.per_pixel = per_pixel
    more = uncut.render(VIEWS, W, H, background=GREY).alpha[0] > 0.5
    assert (more & ~inside).sum() > 0.15 * inside.sum() and not (inside & ~more).any()
    # seen from behind it is culled
    flipped, _ = _one_triangle(points[[0, 2, 1]], colours[[0, 2, 1]], cut=True)
    assert flipped.render(VIEWS, W, H).alpha.max() == 0.0


@pytest.mark.parametrize("per_pixel", [False, True])
def test_a_translucent_surfel_blends_over_what_is_behind_it(per_pixel):
    """A surfel with opacity 0.5 (a geom with alpha 0.5) in front of an opaque one: half of each inside its hard
    edge, the opaque one alone outside it."""
    face = axis_angle_quat(np.array([1.0, 0.0, 0.0]), math.pi)
    s = Splats.from_rgb([[0.0, 0.0, 2.0], [0.0, 0.0, 1.6]], np.stack([face] * 2),
                        [[0.4, 0.3, 1e-4], [0.05, 0.05, 1e-4]], [1.0, 0.5], [RED, GREEN])
    f = SplatRasterizer(s, device="cpu", per_pixel=per_pixel, surfels=np.ones(2, bool)).render(VIEWS, W, H)
    cy, cx = int(K[1, 2]), int(K[0, 2])
    np.testing.assert_allclose(f.rgb[0, cy, cx], [0.5, 0.5, 0.0], atol=1e-5)
    np.testing.assert_allclose(f.rgb[0, cy, cx + 12], RED, atol=1e-5)  # 12 px out: past the small disk's 8 px
    assert f.alpha[0, cy, cx] == 1.0
