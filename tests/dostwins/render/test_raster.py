"""The Warp splat rasterizer: the analytic 2D gaussian, parity with gsplat's reference path, both
compositing kernels, batching over views and worlds, bodies moving and rotating with their SH, and
depth composition with a mesh rendering."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dostwins.geometry import axis_angle_quat as _axis_angle_quat
from dostwins.geometry import quat_to_mat
from dostwins.render.binding import quat_mul
from dostwins.render.raster import SplatRasterizer, Views
from dostwins.render.reference import render_reference
from dostwins.render.sh import rotate_sh
from dostwins.render.splats import Splats

W, H = 72, 56
K = np.array([[80.0, 0.0, 35.7], [0.0, 78.0, 28.2], [0.0, 0.0, 1.0]])


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    return _axis_angle_quat(axis / np.linalg.norm(axis), angle)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(1.0 / mse)


def viewmat(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV: x right, y down, z forward) of a camera at eye looking at target."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])  # rows: camera axes in the world
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, -R @ eye
    return M


def random_scene(rng: np.random.Generator, n: int, degree: int = 3) -> Splats:
    return Splats(rng.uniform([-1, -0.8, 2.0], [1, 0.8, 4.0], (n, 3)), rng.normal(size=(n, 4)),
                  np.exp(rng.uniform(-4.0, -2.3, (n, 3))), rng.uniform(0.05, 0.99, n),
                  rng.normal(scale=0.4, size=(n, (degree + 1) ** 2, 3)))


def render(splats: Splats, vm: np.ndarray, per_pixel: bool = False, **kw):
    return SplatRasterizer(splats, device="cpu", per_pixel=per_pixel).render(Views.from_viewmats(vm, K), W, H, **kw)


def test_single_gaussian_matches_the_analytic_2d_gaussian():
    # an axis-aligned gaussian facing the camera: its image is a 2D gaussian with covariance
    # (f s / z)^2 + 0.3 (gsplat's blur) per axis, scaled by the opacity
    z, sx, sy, op = 3.0, 0.02, 0.035, 0.8
    s = Splats.from_rgb([[0.1, -0.05, z]], [[1, 0, 0, 0]], [[sx, sy, 1e-4]], [op], [[0.9, 0.4, 0.2]])
    f = render(s, np.eye(4))
    mx, my = K[0, 0] * 0.1 / z + K[0, 2], K[1, 1] * -0.05 / z + K[1, 2]
    vx, vy = (K[0, 0] * sx / z) ** 2 + 0.3, (K[1, 1] * sy / z) ** 2 + 0.3
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    g = op * np.exp(-0.5 * ((xs - mx) ** 2 / vx + (ys - my) ** 2 / vy))
    expect = np.where(g >= 1 / 255, np.minimum(g, 0.999), 0.0)
    np.testing.assert_allclose(f.alpha[0], expect, atol=2e-5)
    np.testing.assert_allclose(f.rgb[0], expect[..., None] * [0.9, 0.4, 0.2], atol=2e-5)
    covered = expect > 0
    assert covered.sum() > 20
    np.testing.assert_allclose(f.depth[0][covered], z, rtol=1e-5)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_parity_with_the_gsplat_reference(degree):
    rng = np.random.default_rng(degree)
    s = random_scene(rng, 1500, degree)
    vm = viewmat(np.array([0.3, -0.4, -0.5]), np.array([0.0, 0.0, 3.0]), up=(0, -1, 0))
    bg = (0.2, 0.5, 0.1)
    ours = render(s, vm, background=bg)
    ref = render_reference(s, vm, K, W, H, background=bg)
    assert ours.alpha.mean() > 0.3  # the scene fills the view
    assert psnr(ours.rgb, ref.rgb) >= 40.0
    np.testing.assert_allclose(ours.alpha, ref.alpha, atol=1e-3)
    solid = ref.alpha > 0.5
    np.testing.assert_allclose(ours.depth[solid], ref.depth[solid], rtol=1e-3)
    assert np.mean(np.abs(ours.median_depth - ref.median_depth) < 1e-3) > 0.99


def test_a_gaussian_that_would_end_every_pixel_of_a_row_ends_them():
    """Three stacked full-frame gaussians: the second would push every pixel's transmittance below 1e-4, so
    every pixel stops before it, and the third (behind) must not show either: both kernels agree with the
    closed form (gsplat's rule)."""
    k = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    s = Splats.from_rgb([[0, 0, 2.0], [0, 0, 2.1], [0, 0, 2.2]], [[1, 0, 0, 0]] * 3, [[50, 50, 1e-4]] * 3,
                        [0.95, 0.9999, 0.9], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    for per_pixel in (True, False):
        f = SplatRasterizer(s, device="cpu", per_pixel=per_pixel).render(Views.from_viewmats(np.eye(4), k), 32, 32)
        np.testing.assert_allclose(f.rgb[0], np.broadcast_to([0.95, 0.0, 0.0], (32, 32, 3)), atol=1e-3)
        np.testing.assert_allclose(f.alpha[0], 0.95, atol=1e-3)


def test_per_pixel_and_per_tile_kernels_agree():
    rng = np.random.default_rng(5)
    s = random_scene(rng, 2000, 2)
    a, b = render(s, np.eye(4), per_pixel=False), render(s, np.eye(4), per_pixel=True)
    for x, y in ((a.rgb, b.rgb), (a.alpha, b.alpha), (a.depth, b.depth), (a.median_depth, b.median_depth)):
        np.testing.assert_allclose(x, y, atol=1e-4)
    assert a.intersections == b.intersections


def test_views_and_worlds_batch_like_single_renders():
    rng = np.random.default_rng(6)
    s = random_scene(rng, 800, 1)
    body = (rng.uniform(size=800) < 0.5).astype(np.int32)  # half the gaussians on body 1
    pos = np.array([[[0, 0, 0], [0.0, 0.0, 0.0]], [[0, 0, 0], [0.2, -0.1, 0.3]]], np.float32)
    quat = np.array([[[1, 0, 0, 0], [1, 0, 0, 0]], [[1, 0, 0, 0], axis_angle_quat([0, 1, 0], 0.3)]], np.float32)
    vms = [np.eye(4), viewmat(np.array([0.5, 0, 0]), np.array([0, 0, 3.0]), up=(0, -1, 0))]
    r = SplatRasterizer(s, body=body, device="cpu")
    batch = r.render(Views.from_viewmats(np.stack(vms * 2), np.stack([K] * 4), world=[0, 0, 1, 1]), W, H,
                     body_pos=pos, body_quat=quat)
    for v, (w, vm) in enumerate([(0, vms[0]), (0, vms[1]), (1, vms[0]), (1, vms[1])]):
        one = r.render(Views.from_viewmats(vm, K), W, H, body_pos=pos[w], body_quat=quat[w])
        np.testing.assert_allclose(batch.rgb[v], one.rgb[0], atol=1e-5)
        np.testing.assert_allclose(batch.depth[v], one.depth[0], atol=1e-4)
    assert np.abs(batch.rgb[0] - batch.rgb[2]).max() > 0.1  # the moved body shows


def test_posing_a_body_equals_rendering_the_posed_splats():
    rng = np.random.default_rng(7)
    local = random_scene(rng, 1200, 3)
    local.means -= np.array([0, 0, 3.0], np.float32)  # around the body origin
    q = axis_angle_quat(rng.normal(size=3), 0.7)
    p = np.array([0.1, 0.0, 3.0])
    R = quat_to_mat(q)
    world = Splats(local.means @ R.T + p, quat_mul(q, local.quats), local.scales, local.opacities,
                   rotate_sh(local.sh, R))
    vm = viewmat(np.array([0.4, -0.2, 0.2]), p)
    bound = SplatRasterizer(local, body=np.ones(len(local), np.int32), device="cpu").render(
        Views.from_viewmats(vm, K), W, H, body_pos=[[0, 0, 0], p], body_quat=[[1, 0, 0, 0], q])
    ref = render_reference(world, vm, K, W, H)
    assert bound.alpha.mean() > 0.2
    assert psnr(bound.rgb, ref.rgb) >= 40.0


def test_rotated_body_seen_from_a_rotated_camera_gives_the_same_image():
    # view-dependent colour (SH degree 3) must turn with the body: rotating the body and the camera
    # together about the same point cannot change the image
    rng = np.random.default_rng(8)
    s = random_scene(rng, 1500, 3)
    s.means -= np.array([0, 0, 3.0], np.float32)
    s.sh[:, 1:] *= 3.0  # strong view dependence
    vm = viewmat(np.array([0.0, 0.0, -3.0]), np.zeros(3), up=(0, -1, 0))
    r = SplatRasterizer(s, body=np.ones(len(s), np.int32), device="cpu")
    base = r.render(Views.from_viewmats(vm, K), W, H, body_pos=np.zeros((2, 3)),
                    body_quat=[[1, 0, 0, 0], [1, 0, 0, 0]])
    q = axis_angle_quat([0.3, 1.0, 0.2], 1.1)
    R = quat_to_mat(q)
    vm_rot = vm.copy()
    vm_rot[:3, :3] = vm[:3, :3] @ R.T  # camera carried by the same rotation about the origin
    turned = r.render(Views.from_viewmats(vm_rot, K), W, H, body_pos=np.zeros((2, 3)),
                      body_quat=[[1, 0, 0, 0], q])
    assert base.alpha.mean() > 0.2
    assert psnr(turned.rgb, base.rgb) >= 45.0
    # ... while rotating the camera alone does change it
    alone = r.render(Views.from_viewmats(vm_rot, K), W, H, body_pos=np.zeros((2, 3)),
                     body_quat=[[1, 0, 0, 0], [1, 0, 0, 0]])
    assert psnr(alone.rgb, base.rgb) < 25.0


@pytest.mark.parametrize("per_pixel", [False, True])
def test_depth_composition_with_a_mesh(per_pixel):
    # an opaque splat wall at z = 3 over the left half; a mesh plane at z = 2 (in front) on the top
    # half and at z = 4 (behind) on the bottom half
    ys, xs = np.mgrid[-0.45:0.45:40j, -0.6:0.0:30j]
    means = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 3.0)], 1)
    s = Splats.from_rgb(means, [[1, 0, 0, 0]] * len(means), [[0.02, 0.02, 1e-3]] * len(means),
                        [0.99] * len(means), [[1.0, 0.0, 0.0]] * len(means))
    mesh_depth = np.where(np.arange(H)[:, None] < H // 2, 2.0, 4.0) * np.ones((H, W))
    mesh_depth[:, -6:] = np.inf  # no mesh at the right edge
    mesh_rgb = np.zeros((H, W, 3))
    mesh_rgb[..., 2] = 1.0
    f = render(s, np.eye(4), per_pixel=per_pixel, mesh_depth=mesh_depth[None], mesh_rgb=mesh_rgb[None],
               background=(0, 1, 0))
    rgb, depth = f.rgb[0], f.depth[0]
    wall_row_top, wall_row_bottom, col = 20, 36, 28  # inside the wall (pixels x 20..35, y 17..39)
    np.testing.assert_allclose(rgb[wall_row_top, col], [0, 0, 1], atol=1e-6)  # mesh in front hides the wall
    assert depth[wall_row_top, col] == pytest.approx(2.0)
    np.testing.assert_allclose(rgb[wall_row_bottom, col], [1, 0, 0], atol=5e-3)  # the wall hides the mesh
    assert depth[wall_row_bottom, col] == pytest.approx(3.0, abs=5e-3)
    np.testing.assert_allclose(rgb[wall_row_bottom, W - 10], [0, 0, 1], atol=1e-6)  # mesh, no splats
    np.testing.assert_allclose(rgb[wall_row_bottom, W - 2], [0, 1, 0], atol=1e-6)  # nothing: background
    assert f.alpha[0, wall_row_bottom, W - 2] == 0.0 and depth[wall_row_bottom, W - 2] == 0.0


def test_empty_and_culled_scenes_render_the_background():
    s = Splats.from_rgb([[0, 0, -1.0], [0, 0, 0.001], [50.0, 0, 1.0]], [[1, 0, 0, 0]] * 3,
                        [[0.01, 0.01, 0.01]] * 3, [0.9, 0.9, 0.9], [[1, 1, 1]] * 3)
    f = render(s, np.eye(4), background=(0.3, 0.3, 0.3))
    assert f.intersections == 0
    np.testing.assert_allclose(f.rgb, 0.3)
    assert not f.alpha.any()


def test_bad_arguments_are_refused():
    s = random_scene(np.random.default_rng(0), 10, 0)
    with pytest.raises(ValueError, match="one entry per gaussian"):
        SplatRasterizer(s, body=np.zeros(3, np.int32), device="cpu")
    r = SplatRasterizer(s, body=np.full(10, 2, np.int32), device="cpu")
    with pytest.raises(ValueError, match="do not cover"):
        r.render(Views.from_viewmats(np.eye(4), K), W, H, body_pos=np.zeros((2, 3)),
                 body_quat=np.tile([1.0, 0, 0, 0], (2, 1)))
    with pytest.raises(ValueError, match="non-zero"):
        r.render(Views.from_viewmats(np.eye(4), K), W, H, body_pos=np.zeros((3, 3)), body_quat=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="world 1"):
        r.render(Views.from_viewmats(np.eye(4), K, world=[1]), W, H, body_pos=np.zeros((3, 3)),
                 body_quat=np.tile([1.0, 0, 0, 0], (3, 1)))


@pytest.mark.parametrize("per_pixel", [False, True])
def test_colour_only_frames_equal_the_full_ones(per_pixel):
    s = random_scene(np.random.default_rng(9), 1500, 1)
    r = SplatRasterizer(s, device="cpu", per_pixel=per_pixel)
    full = r.render(Views.from_viewmats(np.eye(4), K), W, H)
    fast = r.render(Views.from_viewmats(np.eye(4), K), W, H, depth=False)
    np.testing.assert_array_equal(fast.rgb, full.rgb)
    np.testing.assert_array_equal(fast.alpha, full.alpha)
    assert full.depth.max() > 2.0 and fast.depth is None and fast.median_depth is None


def test_splats_with_normals_are_lit_as_their_body_turns():
    """A flat splat facing the camera, its normal towards the camera, a light shining away from the
    camera: lit by ambient + diffuse; turned half a turn about x (same footprint), by ambient only; a
    splat without a normal (a scan) keeps its colour either way."""
    flat = Splats(np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]), np.tile([1.0, 0, 0, 0], (2, 1)),
                  np.tile([0.05, 0.05, 0.001], (2, 1)), np.array([0.9, 0.9]),
                  np.tile(((np.array([0.5, 0.4, 0.3]) - 0.5) / 0.28209479177387814)[None, None], (2, 1, 1)))
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    r = SplatRasterizer(flat, body=np.array([1, 1]), device="cpu", normals=normals)
    r.set_lights(0.3, np.array([[0.0, 0.0, 2.0]]), np.array([0.6]))  # directions are normalized
    views = Views.from_viewmats(np.eye(4), K)
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0]])  # body 1 three metres in front of the camera

    def centre_rgb(quat, x):
        f = r.render(views, W, H, body_pos=pos, body_quat=np.stack([[1.0, 0, 0, 0], quat]))
        u = int(round(K[0, 0] * x / 3.0 + K[0, 2]))
        return f.rgb[0, int(K[1, 2]), u] / f.alpha[0, int(K[1, 2]), u]

    front = np.array([1.0, 0, 0, 0])
    back = axis_angle_quat([1, 0, 0], math.pi)
    np.testing.assert_allclose(centre_rgb(front, 0.0), 0.9 * np.array([0.5, 0.4, 0.3]), rtol=1e-3)
    np.testing.assert_allclose(centre_rgb(back, 0.0), 0.3 * np.array([0.5, 0.4, 0.3]), rtol=1e-3)
    np.testing.assert_allclose(centre_rgb(front, 0.3), centre_rgb(back, 0.3), rtol=1e-5)
    np.testing.assert_allclose(centre_rgb(back, 0.3), [0.5, 0.4, 0.3], rtol=1e-3)
    with pytest.raises(ValueError, match="normals must be"):
        SplatRasterizer(flat, device="cpu", normals=np.zeros((3, 3)))
