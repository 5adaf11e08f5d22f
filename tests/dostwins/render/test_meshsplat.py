"""Mesh -> splat: samples lie on their geoms, counts follow area, colours follow rgba / material / texture."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest

from dostwins.render.meshsplat import (geom_area, normal_quats, sample_surfaces, splats_from_model,
                                       visual_geoms)
from dostwins.render.splats import quat_matrices
from tests.dostwins.helpers import bare_scene

_CUBE_V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.04
_CUBE_F = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
           (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # outward (counter-clockwise seen from outside)


def _xml(texture_png: str) -> str:
    uv = np.c_[0.25 + 0.25 * (_CUBE_V[:, 0] / 0.04 + 1), np.full(8, 0.5)]  # u < 0.5 exactly where x < 0
    def flat(a):
        return " ".join(map(str, np.ravel(a)))
    return f"""<mujoco><asset>
      <texture name="rb" type="2d" file="{texture_png}"/>
      <material name="tex" texture="rb" rgba="1 1 1 1"/>
      <material name="green" rgba="0.1 0.8 0.2 1"/>
      <mesh name="cube" vertex="{flat(_CUBE_V)}" face="{flat(_CUBE_F)}"/>
      <mesh name="tcube" vertex="{flat(_CUBE_V)}" texcoord="{flat(uv)}" face="{flat(_CUBE_F)}"/>
    </asset><worldbody>
      <geom name="floor" type="plane" size="0 0 0.1" rgba="0.3 0.3 0.3 1"/>
      <geom name="pad" type="plane" size="0.2 0.1 0.1" pos="1 1 0.01" rgba="0.9 0.9 0.9 1"/>
      <body name="a" pos="0.1 0.2 0.5" euler="0.3 -0.2 0.5"><freejoint/>
        <geom name="box" type="box" size="0.05 0.03 0.02" pos="0.02 0 0" euler="0 0 0.4" rgba="1 0 0 1"/>
        <geom name="sphere" type="sphere" size="0.03" pos="0 0.1 0" rgba="0 1 0 1"/>
        <geom name="capsule" type="capsule" size="0.02 0.05" pos="0 -0.1 0" euler="0.5 0 0" rgba="0 0 1 1"/>
        <geom name="hidden" type="box" size="0.05 0.05 0.05" group="3" rgba="1 1 1 1"/>
        <geom name="clear" type="sphere" size="0.05" rgba="1 1 1 0"/>
      </body>
      <body name="b" pos="-0.3 0 0.4"><freejoint/>
        <geom name="cylinder" type="cylinder" size="0.03 0.04" rgba="1 1 0 0.5"/>
        <geom name="ellipsoid" type="ellipsoid" size="0.06 0.03 0.02" pos="0 0.12 0" euler="0.2 0.4 0"
              rgba="0 1 1 1"/>
        <geom name="mesh" type="mesh" mesh="cube" material="green" pos="0.15 0 0" euler="0.1 0.2 0.3"/>
        <geom name="tmesh" type="mesh" mesh="tcube" material="tex" pos="0.3 0 0"/>
      </body>
    </worldbody></mujoco>"""


@pytest.fixture(scope="module")
def model_data(tmp_path_factory):
    from PIL import Image

    png = tmp_path_factory.mktemp("tex") / "red_blue.png"
    Image.fromarray(np.array([[[255, 0, 0], [0, 0, 255]]], np.uint8)).save(png)
    m = mujoco.MjModel.from_xml_string(_xml(str(png)))
    d = mujoco.MjData(m)
    d.qpos[:] = [0.2, -0.1, 0.6, *(np.array([0.9, 0.1, 0.3, -0.2]) / np.linalg.norm([0.9, 0.1, 0.3, -0.2])),
                 -0.2, 0.1, 0.5, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    return m, d


def _gid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _ray_distance(m, d, g, pnt, vec):
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        return mujoco.mj_rayMesh(m, d, g, pnt, vec)
    return mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], pnt, vec, m.geom_type[g])


def test_skips_collision_only_and_transparent_geoms(model_data):
    m, _ = model_data
    names = {m.geom(int(g)).name for g in visual_geoms(m)}
    assert names == {"floor", "pad", "box", "sphere", "capsule", "cylinder", "ellipsoid", "mesh", "tmesh"}
    assert {m.geom(int(g)).name for g in visual_geoms(m, geom_groups=(3,))} == {"hidden"}


def test_every_sample_lies_on_its_geom_with_an_outward_normal(model_data):
    """Seen from 3 mm outside along its normal, each sample is where MuJoCo's own ray test finds the geom."""
    m, d = model_data
    s = sample_surfaces(m, 0.004, seed=1)
    pts, nrm = s.in_world(d)
    rng = np.random.default_rng(0)
    for g in visual_geoms(m):
        idx = np.flatnonzero(s.geom == g)
        assert len(idx) > 10, m.geom(int(g)).name
        idx = rng.choice(idx, min(len(idx), 150), replace=False)
        eps = 0.003
        dist = np.array([_ray_distance(m, d, int(g), pts[i] + eps * nrm[i], -nrm[i]) for i in idx])
        assert np.abs(dist - eps).max() < 2e-4, (m.geom(int(g)).name, np.abs(dist - eps).max())
        assert np.allclose(np.linalg.norm(nrm[idx], axis=1), 1.0)


def test_planes_are_clipped(model_data):
    m, _ = model_data
    s = sample_surfaces(m, 0.02, plane_extent=0.5)
    floor = s.points[s.geom == _gid(m, "floor")]
    pad = s.points[s.geom == _gid(m, "pad")] - [1, 1, 0.01]
    assert np.abs(floor[:, :2]).max() <= 0.5 and np.allclose(floor[:, 2], 0)
    assert np.abs(pad[:, 0]).max() <= 0.2 and np.abs(pad[:, 1]).max() <= 0.1
    assert geom_area(m, _gid(m, "floor"), plane_extent=0.5) == pytest.approx(1.0)


def test_counts_scale_with_area(model_data):
    m, _ = model_data
    spacing = 0.003
    s = sample_surfaces(m, spacing, seed=2)
    expect = {"box": 8 * (0.05 * 0.03 + 0.03 * 0.02 + 0.05 * 0.02), "sphere": 4 * np.pi * 0.03 ** 2,
              "capsule": 4 * np.pi * 0.02 ** 2 + 4 * np.pi * 0.02 * 0.05,
              "cylinder": 2 * np.pi * 0.03 ** 2 + 4 * np.pi * 0.03 * 0.04, "mesh": 6 * 0.08 ** 2,
              "pad": 0.4 * 0.2}
    for name, area in expect.items():
        g = _gid(m, name)
        assert geom_area(m, g) == pytest.approx(area, rel=1e-6)  # mesh vertices are float32
        assert abs((s.geom == g).sum() - area / spacing ** 2) <= 1, name
    coarse = sample_surfaces(m, 2 * spacing, seed=2)
    assert len(coarse) == pytest.approx(len(s) / 4, rel=0.01)


def test_area_uniform_on_a_box_and_an_ellipsoid(model_data):
    """Per-face counts of a box follow face areas; an ellipsoid's samples are not denser at its tips."""
    import trimesh

    m, _ = model_data
    s = sample_surfaces(m, 0.001, bodies=(1, 2), seed=3)
    g = _gid(m, "box")
    R = quat_matrices(m.geom_quat[g])
    local = (s.points[s.geom == g] - m.geom_pos[g]) @ R  # geom frame
    axis = np.argmax(np.abs(local) / m.geom_size[g], axis=1)
    half = m.geom_size[g]
    face = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    frac = np.bincount(axis, minlength=3) / len(axis)
    assert np.allclose(frac, face / face.sum(), atol=0.01)
    g = _gid(m, "ellipsoid")
    radii = m.geom_size[g]
    R = quat_matrices(m.geom_quat[g])
    local = (s.points[s.geom == g] - m.geom_pos[g]) @ R
    tips = np.mean(np.abs(local[:, 0]) > 0.05)  # the caps beyond |x| = 5 cm of the 6 cm semi-axis
    fine = trimesh.creation.icosphere(subdivisions=5)
    fine = trimesh.Trimesh(fine.vertices * radii, fine.faces)
    ref = fine.area_faces[np.abs(fine.triangles_center[:, 0]) > 0.05].sum() / fine.area
    assert abs(tips - ref) < 0.01, (tips, ref)  # ~0.107; mapped sphere directions would give ~0.167


def test_colours_follow_rgba_material_and_texture(model_data):
    m, _ = model_data
    s = sample_surfaces(m, 0.004)
    colour = {"box": [1, 0, 0, 1], "sphere": [0, 1, 0, 1], "cylinder": [1, 1, 0, 0.5],
              "mesh": [0.1, 0.8, 0.2, 1]}  # mesh: default geom rgba + material -> the material's
    for name, rgba in colour.items():
        assert np.allclose(s.rgba[s.geom == _gid(m, name)], rgba, atol=1e-6), name
    g = _gid(m, "tmesh")
    x = s.points[s.geom == g, 0] - m.geom_pos[g][0]
    rgb = s.rgba[s.geom == g, :3]
    assert np.allclose(rgb[x < -1e-4], [1, 0, 0]) and np.allclose(rgb[x > 1e-4], [0, 0, 1])


def test_splats_are_flat_gaussians_in_body_frames(model_data):
    m, _ = model_data
    spacing = 0.004
    groups = splats_from_model(m, spacing, seed=5, max_splats=10 ** 6)
    assert [b for b, _ in groups] == [0, 1, 2]
    s = sample_surfaces(m, spacing, seed=5)
    for b, sp in groups:
        mine = s.body == b
        assert np.allclose(sp.means, s.points[mine], atol=1e-6)  # body-local frame
        z = quat_matrices(sp.quats)[:, :, 2]
        assert np.allclose(z, s.normals[mine], atol=1e-5)
        assert np.allclose(sp.scales, [spacing, spacing, spacing / 10])
        assert np.allclose(sp.opacities, 0.95 * s.rgba[mine, 3])
        assert sp.sh_degree == 0 and np.allclose(sp.rgb, s.rgba[mine, :3], atol=1e-6)
    again = splats_from_model(m, spacing, seed=5, max_splats=10 ** 6)
    assert all(np.array_equal(a.means, b.means) for (_, a), (_, b) in zip(groups, again, strict=True))
    other = splats_from_model(m, spacing, seed=6, max_splats=10 ** 6)
    assert not np.array_equal(groups[1][1].means, other[1][1].means)


def test_normal_quats_edge_cases():
    n = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [0.6, 0, -0.8]], float)
    assert np.allclose(quat_matrices(normal_quats(n))[:, :, 2], n, atol=1e-12)


def test_max_splats_caps_the_count_and_widens_the_spacing(model_data):
    m, _ = model_data
    s = sample_surfaces(m, 0.001, max_samples=5000)
    assert len(s) <= 5000 and s.spacing > 0.001
    groups = splats_from_model(m, 0.001, max_splats=5000)
    assert sum(len(sp) for _, sp in groups) <= 5000
    assert np.allclose(groups[1][1].scales[:, 0], s.spacing)


def test_panda_scene_at_5mm_is_fast_and_binds():
    from dostwins.render.binding import SplatBinding

    scene = bare_scene("panda")
    m = scene.model
    t0 = time.perf_counter()
    groups = splats_from_model(m, 0.005)
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0, elapsed
    drawn = {int(b) for b in np.unique(m.geom_bodyid[visual_geoms(m)])}
    assert {b for b, _ in groups} == drawn and len(drawn) > 10
    robot = sum(len(sp) for b, sp in groups if b > 0)
    area = sum(geom_area(m, int(g)) for g in visual_geoms(m) if m.geom_bodyid[g] > 0)
    assert robot == pytest.approx(area / 0.005 ** 2, rel=0.02)
    binding = SplatBinding.from_groups(m, groups)
    assert len(binding) == sum(len(sp) for _, sp in groups)


def test_panda_mesh_samples_lie_on_the_meshes_mujoco_collides_rays_with():
    """The compiled model's mesh vertices are in the geom frame: samples posed by the bodies are on the
    meshes MuJoCo ray-casts at the same configuration."""
    scene = bare_scene("panda")
    m = scene.model
    d = mujoco.MjData(m)
    scene.binding.set_home(d, q=[0.4, -0.3, 0.2, -2.1, 0.3, 1.8, 0.2])
    mujoco.mj_forward(m, d)
    s = sample_surfaces(m, 0.01, bodies=range(1, m.nbody), seed=4)
    pts, nrm = s.in_world(d)
    idx = np.random.default_rng(0).choice(len(s), 400, replace=False)
    eps = 0.002
    dist = np.array([_ray_distance(m, d, int(s.geom[i]), pts[i] + eps * nrm[i], -nrm[i]) for i in idx])
    assert np.mean(np.abs(dist - eps) < 1e-4) > 0.97  # a concave part in front of a sample is rare


def test_faithful_surfels_lie_on_the_drawn_triangles_with_their_colours_and_fit_a_budget(model_data):
    """Surfels of every visible geom but planes: centred on the triangle they shade from, in their body's frame;
    the lighting vertices carry the geom's rgba, a textured mesh's surfels its texture (fine pieces, one texel
    each); a budget coarsens the spacing until the count fits, and never below one surfel per triangle."""
    from dostwins.render.meshsplat import TEXTURED_EDGE, faithful_splats, splat_geoms
    from dostwins.render.tessellation import geom_triangles

    m, _ = model_data
    geoms = splat_geoms(m)
    assert _gid(m, "floor") not in geoms and _gid(m, "hidden") not in geoms and _gid(m, "clear") not in geoms
    f = faithful_splats(m, np.full(len(geoms), 0.004), geoms)
    g = f.gouraud
    corners = g.points[g.corners]  # (N, 3 corners, 3) in the body frame
    b = np.c_[1.0 - g.bary.sum(axis=1), g.bary]
    assert b.min() >= -1e-9
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", b, corners), f.means, atol=1e-9)
    assert np.array_equal(g.body[g.corners[:, 0]], f.body) and np.array_equal(f.vertex_geom[g.corners[:, 0]], f.geom)
    z = quat_matrices(f.quats)[:, :, 2]
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    np.testing.assert_allclose(z, n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-6)  # in the face's plane
    for name, rgb in (("box", [1, 0, 0]), ("sphere", [0, 1, 0]), ("mesh", [0.1, 0.8, 0.2])):
        assert np.allclose(g.rgb[f.vertex_geom == _gid(m, name)], rgb), name
    t = f.geom == _gid(m, "tmesh")
    x = f.means[t, 0] - m.geom_pos[_gid(m, "tmesh")][0]
    assert np.allclose(f.texture[t][x < -1e-4], [1, 0, 0]) and np.allclose(f.texture[t][x > 1e-4], [0, 0, 1])
    assert np.allclose(f.texture[~t], 1.0)
    fine = 0.7 * TEXTURED_EDGE * 0.004  # a piece's ellipse reaches at most 0.6 of its longest edge from its centre
    assert f.scales[t, 0].max() <= fine < 0.5 * f.scales[~t, 0].max()
    faces = sum(len(geom_triangles(m, int(k)).faces) for k in geoms)
    assert len(f) > 3 * faces
    budget = faithful_splats(m, np.full(len(geoms), 0.004), geoms, max_splats=len(f) // 3)
    assert faces <= len(budget) <= len(f) // 3
    assert len(faithful_splats(m, np.full(len(geoms), 0.004), geoms, max_splats=10)) == faces
