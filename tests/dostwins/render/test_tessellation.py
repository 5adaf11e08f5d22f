"""The triangles MuJoCo draws: primitives at the model's tessellation quality and meshes as compiled, checked against
MuJoCo's own render (which geom each pixel sees, and how far), and the normals it lights their corners with."""

from __future__ import annotations

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize
from dostwins.render.mesh import MeshRenderer
from dostwins.render.tessellation import box_triangles, geom_triangles, mesh_triangles
from dostwins.scene.cameras import intrinsics_matrix, opencv_rotation

_CUBE_V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.03
_CUBE_F = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
           (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # outward (counter-clockwise seen from outside)

# a coarse tessellation (a sphere of 7 slices is a heptagon in outline): drawing the smooth surfaces instead, or
# another tessellation, would miss many pixels
XML = f"""<mujoco><visual><quality numslices="7" numstacks="6" numquads="3"/></visual>
  <asset><mesh name="cube" vertex="{' '.join(map(str, _CUBE_V.ravel()))}"
               face="{' '.join(map(str, np.ravel(_CUBE_F)))}"/></asset>
  <worldbody>
    <camera name="cam" pos="0 -0.55 0.25" xyaxes="1 0 0 0 0.42 0.91"/>
    <geom name="box" type="box" size="0.05 0.03 0.02" pos="-0.12 0.05 0" euler="20 10 30"/>
    <geom name="sphere" type="sphere" size="0.045" pos="0 0.05 0"/>
    <geom name="ellipsoid" type="ellipsoid" size="0.05 0.03 0.02" pos="0.12 0.05 0" euler="10 30 0"/>
    <geom name="capsule" type="capsule" size="0.02 0.04" pos="-0.1 -0.08 0.02" euler="40 0 60"/>
    <geom name="cylinder" type="cylinder" size="0.03 0.025" pos="0.02 -0.08 0" euler="50 20 0"/>
    <geom name="mesh" type="mesh" mesh="cube" pos="0.13 -0.08 0" euler="30 40 10"/>
  </worldbody></mujoco>"""
W = H = 96


def _nearest_triangles(model: mujoco.MjModel, data: mujoco.MjData, cam: int) -> tuple[np.ndarray, np.ndarray]:
    """(geom id per pixel, -1 for none; z depth per pixel) of the front faces of every geom's drawn triangles hit
    by the rays through the pixel centres."""
    K, R, eye = intrinsics_matrix(model, cam, W, H), opencv_rotation(data, cam), data.cam_xpos[cam]
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    rays = rays.reshape(-1, 3) @ R  # world directions, unit z depth
    seg, depth = np.full(len(rays), -1), np.full(len(rays), np.inf)
    for g in range(model.ngeom):
        tri = geom_triangles(model, g)
        p = data.geom_xpos[g] + tri.points @ data.geom_xmat[g].reshape(3, 3).T
        a, b, c = (p[tri.faces[:, k]] for k in range(3))
        e1, e2 = b - a, c - a
        for i in range(0, len(rays), 1024):  # Moller-Trumbore, front faces only
            d = rays[i:i + 1024, None]
            pv = np.cross(d, e2)
            det = np.sum(e1 * pv, axis=-1)
            tv = eye - a
            with np.errstate(divide="ignore", invalid="ignore"):
                bu = np.sum(tv * pv, axis=-1) / det
                qv = np.cross(tv, e1)
                bv = np.sum(d * qv, axis=-1) / det
                t = np.sum(e2 * qv, axis=-1) / det
            hit = (det > 0) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
            t = np.where(hit, t, np.inf).min(axis=1)
            near = t < depth[i:i + 1024]
            depth[i:i + 1024][near], seg[i:i + 1024][near] = t[near], g
    return seg.reshape(H, W), depth.reshape(H, W)


def test_every_pixel_sees_the_triangle_mujoco_draws_there():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = model.camera("cam").id
    look = MeshRenderer(model, {"cam": ImageSize(height=H, width=W)})
    seg, depth = look.segmentation(data, "cam"), look.depth(data, "cam", empty=np.inf)
    look.close()
    ours, z = _nearest_triangles(model, data, cam)
    for g in range(model.ngeom):
        assert (seg == g).sum() > 60, model.geom(g).name
    # a pixel centre within rounding of a triangle's edge may go either way (none does here; the default
    # tessellation instead of the model's misses 0.5% of the pixels and is 2% off in depth)
    assert np.mean(ours != seg) < 0.001, np.mean(ours != seg)
    both = (seg >= 0) & (ours == seg)
    assert np.percentile(np.abs(z[both] - depth[both]) / depth[both], 99) < 1e-5


def test_corner_normals_are_the_ones_mujoco_lights_with():
    """Outward normals on every primitive; a box face's vertices carry its face normal; a mesh corner whose vertex
    normal is far from its face's (a cube's corners: 55 degrees) is lit with the face normal."""
    model = mujoco.MjModel.from_xml_string(XML)
    for g in range(model.ngeom):
        tri = geom_triangles(model, g)
        n = tri.face_normals()
        assert np.all(np.einsum("fkd,fd->fk", tri.normals[tri.faces], n) > 0.0), model.geom(g).name
    cube = mesh_triangles(model, int(model.geom("mesh").dataid[0]))
    n = cube.face_normals()
    np.testing.assert_allclose(cube.normals[cube.faces], np.repeat(n[:, None], 3, axis=1), atol=1e-6)
    assert len(cube.faces) == 12 and len(cube.points) == 24  # 4 corners per face normal: 6 x 4
    box = box_triangles(np.array([0.1, 0.2, 0.3]), 3)
    assert len(box.faces) == 6 * 9 * 2 and np.abs(box.points).max(axis=0).tolist() == [0.1, 0.2, 0.3]
