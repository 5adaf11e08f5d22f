"""Scene files: loading errors that name the field, seeded layouts, cameras that match the pinhole model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dostwins.assets import REPO_ASSETS
from dostwins.render.mesh import MeshRenderer
from dostwins.scene.build import Scene
from dostwins.scene.cameras import intrinsics_matrix, project
from dostwins.scene.spec import SceneError, load_scene, scene_from_dict

SCENES = sorted(p.name for p in (REPO_ASSETS / "scenes").glob("*.toml"))


def ball_scene(camera: dict) -> Scene:
    return Scene(scene_from_dict({
        "name": "ball", "robot": {"name": "widowx"}, "lights": [],
        "objects": [{"name": "ball", "shape": "sphere", "size": [0.008], "fixed": True, "pos": [0.08, 0.05, 0.8],
                     "rgba": [1, 1, 1, 1]}],
        "cameras": [{"name": "c", "size": [224, 160], "pos": [0.6, 0.0, 1.2], "lookat": [0, 0, 0.75], **camera}]}))


@pytest.mark.parametrize("name", SCENES)
def test_shipped_scenes_compile(name):
    spec = load_scene(REPO_ASSETS / "scenes" / name)
    scene = Scene(spec)
    assert scene.model.nbody > 5 and {c.name for c in spec.cameras} <= set(scene.cameras)


@pytest.mark.parametrize("camera", [{"fovy": 50}, {"intrinsics": [200.0, 180.0, 100.0, 70.0]},
                                    {"intrinsics": [150.0, 150.0, 130.0, 95.0]}])
def test_rendered_point_lands_where_the_pinhole_model_says(camera):
    scene = ball_scene(camera)
    m, d = scene.model, mujoco.MjData(scene.model)
    mujoco.mj_forward(m, d)
    r = MeshRenderer(m, {"c": (224, 160)})
    seg = r.segmentation(d, "c")
    ys, xs = np.nonzero(seg == scene.objects["ball"].geoms[0])
    uv = project(m, d, m.camera("c").id, 224, 160, d.xpos[scene.objects["ball"].body])
    assert abs(xs.mean() + 0.5 - uv[0]) < 0.6 and abs(ys.mean() + 0.5 - uv[1]) < 0.6
    K = intrinsics_matrix(m, m.camera("c").id, 224, 160)
    if "intrinsics" in camera:
        np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], camera["intrinsics"], rtol=1e-9)
    depth = r.depth(d, "c")
    dist = np.linalg.norm(d.xpos[scene.objects["ball"].body] - d.cam_xpos[m.camera("c").id])
    assert abs(depth[int(ys.mean()), int(xs.mean())] - dist) < 0.02  # depth is along the view axis, near the ray
    rgb = r.rgb(d, "c")
    assert rgb.shape == (160, 224, 3) and rgb[ys, xs].mean() > 150


def test_camera_calibration_file_overrides_the_scene(tmp_path):
    cal = tmp_path / "c.toml"
    cal.write_text("size = [224, 160]\nintrinsics = [210.0, 205.0, 115.0, 78.0]\npos = [0.55, 0.05, 1.25]\n"
                   "lookat = [0.0, 0.0, 0.75]\n")
    scene = ball_scene({"fovy": 50, "calibration": str(cal)})
    m = scene.model
    c = m.camera("c").id
    np.testing.assert_allclose(m.cam_pos[c], [0.55, 0.05, 1.25])
    np.testing.assert_allclose(intrinsics_matrix(m, c, 224, 160)[[0, 1, 0, 1], [0, 1, 2, 2]], [210, 205, 115, 78])
    cal.write_text("fov = 3\n")
    with pytest.raises(SceneError, match=r"c\.toml: unknown fields \['fov'\]"):
        ball_scene({"calibration": str(cal)})


def test_layouts_are_seeded_and_keep_their_distance():
    scene = Scene(load_scene(REPO_ASSETS / "scenes" / "fruits_in_basket.toml"))
    d1, d2 = mujoco.MjData(scene.model), mujoco.MjData(scene.model)
    scene.reset(d1, np.random.default_rng(5))
    scene.reset(d2, np.random.default_rng(5))
    np.testing.assert_array_equal(d1.qpos, d2.qpos)
    basket = d1.xpos[scene.objects["basket"].body].copy()
    scene.reset(d2, np.random.default_rng(6))
    assert not np.array_equal(d1.qpos, d2.qpos)
    for seed in range(20):
        scene.reset(d1, np.random.default_rng(seed))
        xy = np.array([d1.xpos[scene.objects[f].body][:2] for f in ("apple", "lemon", "pear", "basket")])
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(4)
        assert dist.min() >= 0.13 - 1e-9
    assert not np.allclose(d1.xpos[scene.objects["basket"].body], basket)  # the fixed basket moves per episode


def test_objects_rest_on_the_table():
    scene = Scene(load_scene(REPO_ASSETS / "scenes" / "fruits_in_basket.toml"))
    d = mujoco.MjData(scene.model)
    scene.reset(d, np.random.default_rng(0))
    z0 = {f: d.xpos[scene.objects[f].body][2] for f in ("apple", "lemon", "pear")}
    mujoco.mj_step(scene.model, d, nstep=500)
    for f, z in z0.items():
        assert abs(d.xpos[scene.objects[f].body][2] - z) < 0.003, f  # spawned at rest, not dropped or sunk


@pytest.mark.parametrize("change, match", [
    ({"objects": [{"name": "a", "shape": "cube", "size": [0.1]}]}, r"objects\[0\]\.geoms\[0\]\.shape: 'cube'"),
    ({"objects": [{"name": "a", "shape": "box", "size": [0.1]}]}, r"objects\[0\]\.geoms\[0\]\.size: expected 3"),
    ({"objects": [{"name": "a", "shape": "box", "size": [0.1, 0.1, 0.1], "colour": [1, 0, 0, 1]}]},
     r"objects\[0\]\.colour: unknown field"),
    ({"objects": [{"name": "a", "shape": "sphere", "size": [0.1]}, {"name": "a", "shape": "sphere", "size": [0.1]}]},
     r"objects\[1\]\.name: 'a' is used twice"),
    ({"cameras": [{"name": "c", "size": [224, 224], "fovy": 500, "pos": [1, 0, 1]}]}, r"cameras\[0\]\.fovy"),
    ({"cameras": [{"name": "c", "size": [224]}]}, r"cameras\[0\]\.size: expected \[width, height\]"),
    ({"timestep": 0.5}, "timestep must be in"),
    ({"objects": [{"name": "b", "shape": "sphere", "size": [0.01], "parent": "nope", "fixed": True,
                   "pos": [0, 0, 0]}]}, r"objects\[0\]\.parent: 'nope' is not a fixed object"),
])
def test_bad_scenes_name_the_field(change, match):
    with pytest.raises(SceneError, match=match):
        scene_from_dict({"name": "x", **change}, "bad.toml")


def test_scene_file_errors(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "none.toml")
    (tmp_path / "s.toml").write_text("name = \n")
    with pytest.raises(SceneError, match=r"s\.toml: not valid TOML"):
        load_scene(tmp_path / "s.toml")
