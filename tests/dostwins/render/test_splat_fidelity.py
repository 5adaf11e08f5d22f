"""Splats made from meshes look like the mesh render: MuJoCo's lighting model reproduced, and a splat render of a
scene within a PSNR of its mesh render (issue 15's figure, bench/splat_fidelity.py, at a smaller size)."""

from __future__ import annotations

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize
from dostwins.calib.appearance import psnr
from dostwins.render.lighting import geom_materials, light_rows, shade
from dostwins.render.meshsplat import geom_rgba
from dostwins.render.twin import TwinRenderer
from dostwins.scene.build import Scene
from dostwins.scene.cameras import intrinsics_matrix, opencv_rotation
from dostwins.scene.spec import load_scene
from dostwins.assets import REPO_ASSETS

SCENE = REPO_ASSETS / "scenes" / "pick_cube.toml"


def _scene_and_state() -> tuple[Scene, mujoco.MjData]:
    scene = Scene(load_scene(SCENE))
    data = mujoco.MjData(scene.model)
    scene.reset(data, np.random.default_rng(0))
    return scene, data


def test_the_lighting_model_is_mujocos():
    """Floor and table-top pixels of MuJoCo's render (headlight, a directional and a spot light, specular) are
    what lighting.shade computes at the surface points the depth map gives, to a few 1/255 (MuJoCo lights per
    vertex); without the table's highlight, or without the headlight, they are not."""
    scene, data = _scene_and_state()
    m = scene.model
    W = H = 96
    twin = TwinRenderer(scene, {"robot/wrist": ImageSize(height=H, width=W)}, "mesh")
    cam = m.camera("robot/wrist").id
    rgb = twin.render(data, "robot/wrist").astype(float) / 255.0
    z = twin.mesh.depth(data, "robot/wrist", empty=0.0)
    seg = twin.mesh.segmentation(data, "robot/wrist")
    K, R, eye = intrinsics_matrix(m, cam, W, H), opencv_rotation(data, cam), data.cam_xpos[cam]
    v, u = np.mgrid[0:H, 0:W]
    pts = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1) @ R + eye
    table = m.geom("table").id
    top = data.geom_xpos[table][2] + m.geom_size[table][2]
    for g, keep in ((m.geom("floor").id, seg == m.geom("floor").id),
                    (table, (seg == table) & (np.abs(pts[..., 2] - top) < 1e-3))):
        assert keep.sum() > 200
        n = np.tile(data.geom_xmat[g].reshape(3, 3)[:, 2], (int(keep.sum()), 1))
        col = np.tile(geom_rgba(m, g)[:3], (len(n), 1))
        mat = np.tile(geom_materials(m, [g]), (len(n), 1))
        rows, ambient = light_rows(m, data)
        err = lambda rows, mat: np.sqrt(np.mean((shade(col, pts[keep], n, mat, rows, ambient, eye, R[2])  # noqa: E731
                                                 - rgb[keep]) ** 2)) * 255
        assert err(rows, mat) < 5.0, m.geom(g).name  # MuJoCo lights per vertex (Gouraud): a little off
        if g == table:  # the spot light's highlight on the table (the floor shows none from here)
            no_spec = mat.copy()
            no_spec[:, 0] = 0.0
            assert err(rows, no_spec) > err(rows, mat) + 1.0
        assert err(rows[1:], mat) > err(rows, mat) + 5.0, m.geom(g).name  # rows[0] is the headlight
    twin.close()


def test_a_splat_render_is_close_to_the_mesh_render():
    """pick_cube's front and wrist cameras at 112x112, splat vs mesh: above 45 and 35 dB (66.5 and 43.4 dB when
    written; 50.8 and 54.3 dB at 224x224 in the bench; 14.4 / 12.6 dB before the splats were made faithful, 24.9 /
    24.9 dB with soft gaussians), with fewer than 150k splats."""
    scene, data = _scene_and_state()
    size = {"front": ImageSize(height=112, width=112), "robot/wrist": ImageSize(height=112, width=112)}
    mesh = TwinRenderer(scene, size, "mesh")
    splat = TwinRenderer(scene, size, "splat", device="cpu")
    front = psnr([splat.render(data, "front")], [mesh.render(data, "front")])
    wrist = psnr([splat.render(data, "robot/wrist")], [mesh.render(data, "robot/wrist")])
    assert front > 45.0 and wrist > 35.0, (front, wrist)
    assert 10_000 < splat.splat_count < 150_000
    mesh.close()
    splat.close()
