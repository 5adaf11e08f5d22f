"""Scene files: loading errors that name the field, seeded layouts, cameras that match the pinhole model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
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
    m = scene.model
    assert m.nbody > 5 and {c.name for c in spec.cameras} <= set(scene.cameras)
    # the floor and headlight defaults are the values the builder always used: shipped scenes render the same
    np.testing.assert_array_equal(m.geom_rgba[m.geom("floor").id], np.float32([0.35, 0.37, 0.4, 1.0]))
    head = m.vis.headlight
    for got, want in [(head.ambient, 0.35), (head.diffuse, 0.4), (head.specular, 0.5)]:
        np.testing.assert_array_equal(got, np.full(3, want, np.float32))


def test_floor_colour_and_headlight_are_scene_fields():
    def floor_view(**fields):
        """A 32 x 24 render of the bare floor beside the table, lit by the headlight alone."""
        scene = Scene(scene_from_dict({"name": "f", "robot": {"name": "widowx"}, "lights": [], **fields, "cameras": [
            {"name": "c", "size": [32, 24], "fovy": 30, "pos": [0.0, 1.8, 1.0], "lookat": [0.0, 2.2, 0.0]}]}))
        d = mujoco.MjData(scene.model)
        scene.reset(d, np.random.default_rng(0))
        image = MeshRenderer(scene.model, {"c": ImageSize(width=32, height=24)}).rgb(d, "c")
        return scene.model, image.reshape(-1, 3).mean(0)

    m, grey = floor_view()
    m, green = floor_view(floor={"rgba": [0.1, 0.6, 0.2, 1.0]})
    np.testing.assert_allclose(m.geom_rgba[m.geom("floor").id], [0.1, 0.6, 0.2, 1.0], rtol=1e-6)
    assert abs(grey[1] - grey[0]) < 10 and green[1] > 2 * green[0] and green[1] > 2 * green[2]
    m, dim = floor_view(headlight={"ambient": [0.05, 0.05, 0.05], "diffuse": [0.1, 0.1, 0.1], "specular": [0, 0, 0]})
    np.testing.assert_allclose(m.vis.headlight.ambient, [0.05] * 3, rtol=1e-6)
    np.testing.assert_allclose(m.vis.headlight.diffuse, [0.1] * 3, rtol=1e-6)
    np.testing.assert_array_equal(m.vis.headlight.specular, [0, 0, 0])
    assert dim.mean() < 0.5 * grey.mean()
    _, dark = floor_view(headlight={"ambient": [0, 0, 0], "diffuse": [0, 0, 0], "specular": [0, 0, 0]})
    assert dark.max() < 1  # no headlight and no lights: black


@pytest.mark.parametrize("camera", [{"fovy": 50}, {"intrinsics": [200.0, 180.0, 100.0, 70.0]},
                                    {"intrinsics": [150.0, 150.0, 130.0, 95.0]}])
def test_rendered_point_lands_where_the_pinhole_model_says(camera):
    scene = ball_scene(camera)
    m, d = scene.model, mujoco.MjData(scene.model)
    mujoco.mj_forward(m, d)
    r = MeshRenderer(m, {"c": ImageSize(width=224, height=160)})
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
    cal.write_text("size = [320, 240]\nintrinsics = [300.0, 300.0, 160.0, 120.0]\n")
    scene = ball_scene({"fovy": 50, "quat": [1, 0, 0, 0], "calibration": str(cal)})
    assert scene.cameras["c"] == ImageSize(width=320, height=240)  # the file's size is what renders
    cal.write_text("lookat = [0.1, 0.0, 0.75]\n")  # the file's lookat wins over the scene's quat
    scene = ball_scene({"fovy": 50, "quat": [1, 0, 0, 0], "calibration": str(cal)})
    assert not np.allclose(scene.model.cam_quat[scene.model.camera("c").id], [1, 0, 0, 0])
    quat = np.array([0.61, 0.35, 0.36, 0.61]) / np.linalg.norm([0.61, 0.35, 0.36, 0.61])
    cal.write_text(f"pos = [0.9, 0.0, 1.3]\nquat = {quat.tolist()}\n")  # the file's quat wins over the scene's lookat
    scene = ball_scene({"fovy": 50, "calibration": str(cal)})
    d = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, d)
    want = np.zeros(9)
    mujoco.mju_quat2Mat(want, quat)
    np.testing.assert_allclose(d.cam_xmat[scene.model.camera("c").id], want, atol=1e-9)
    for text, match in [("fov = 3\n", r"c\.toml: unknown fields \['fov'\]"),
                        ("quat = [1, 0, 0, 0]\nlookat = [0, 0, 0]\n", "quat or lookat, not both"),
                        ("intrinsics = [0.0, 100.0, 50.0, 50.0]\n", "fx and fy must be > 0"),
                        ("size = [640]\n", r"size: expected \[width, height\]")]:
        cal.write_text(text)
        with pytest.raises(SceneError, match=match):
            ball_scene({"calibration": str(cal)})


def test_an_objects_mass_is_split_by_the_true_volumes_of_its_geoms():
    """A mesh geom (the pear, watertight) and a box in one object: each gets the object's mass in proportion to
    its volume (the mesh's from trimesh), so the centre of mass and the inertia are where the shapes put them."""
    import trimesh

    pear = trimesh.load(REPO_ASSETS / "objects" / "pear.obj", force="mesh")
    box = [0.02, 0.02, 0.02]
    scene = Scene(scene_from_dict({"name": "m", "robot": {"name": "widowx"}, "objects": [
        {"name": "thing", "mass": 0.3, "pos": [0.0, 0.0, 0.9], "geoms": [
            {"shape": "mesh", "mesh": "objects/pear.obj", "size": [], "pos": [0.0, 0.0, 0.0]},
            {"shape": "box", "size": box, "pos": [0.2, 0.0, 0.0]}]}]}))
    m = scene.model
    b = scene.objects["thing"].body
    v_mesh, v_box = pear.volume, 8 * box[0] * box[1] * box[2]
    m_mesh, m_box = 0.3 * v_mesh / (v_mesh + v_box), 0.3 * v_box / (v_mesh + v_box)
    assert m.body_mass[b] == pytest.approx(0.3)
    com = (m_mesh * np.asarray(pear.center_mass) + m_box * np.array([0.2, 0.0, 0.0])) / 0.3
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.xipos[b] - d.xpos[b], com, atol=1e-6)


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


def test_rotated_objects_rest_on_the_table():
    scene = Scene(scene_from_dict({"name": "r", "robot": {"name": "widowx"}, "objects": [
        {"name": "can", "shape": "cylinder", "size": [0.03, 0.06], "euler": [1.5707963, 0, 0], "pos": [0.1, 0.0]},
        {"name": "box", "shape": "box", "size": [0.05, 0.01, 0.02], "euler": [1.5707963, 0, 0.4],
         "pos": [-0.1, 0.1]}]}))
    d = mujoco.MjData(scene.model)
    scene.reset(d, np.random.default_rng(0))
    z0 = {n: d.xpos[scene.objects[n].body][2] for n in ("can", "box")}
    assert z0["can"] == pytest.approx(0.75 + 0.03, abs=1e-6)  # lying on its side: its radius up
    assert z0["box"] == pytest.approx(0.75 + 0.01, abs=1e-6)  # on its 0.05 x 0.02 face
    mujoco.mj_step(scene.model, d, nstep=300)
    for n, z in z0.items():
        assert abs(d.xpos[scene.objects[n].body][2] - z) < 0.003, n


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
    ({"timestep": 0.5}, "timestep: expected a number in"),
    ({"objects": [{"name": "b", "shape": "sphere", "size": [0.01], "parent": "nope", "fixed": True,
                   "pos": [0, 0, 0]}]}, r"objects\[0\]\.parent: 'nope' is not a fixed object"),
    ({"objects": [{"name": "b", "shape": "sphere", "size": [0.01], "parent": "b", "fixed": True,
                   "pos": [0, 0, 0]}]}, r"objects\[0\]\.parent: 'b' is not a fixed object listed before it"),
    ({"lights": [{"pos": [0, 1]}]}, r"lights\[0\]\.pos: expected 3 numbers"),
    ({"randomize": {"light": "x"}}, r"randomize\.light: expected a number"),
    ({"randomize": {"camera_pos": -1.0}}, r"randomize\.camera_pos: expected a number in \[0"),
    ({"randomize": {"table_rgba": [[1, 0]]}}, r"randomize\.table_rgba\[0\]: expected 4 numbers"),
    ({"table": {"rgba": [1, 0, 0]}}, r"table\.rgba: expected 4 numbers"),
    ({"robot": {"name": "panda", "pos": [0, 0]}}, r"robot\.pos: expected 3 numbers"),
    ({"robot": {"name": "panda", "yaw": "a"}}, r"robot\.yaw: expected a number"),
    ({"objects": [{"name": "k", "shape": "box", "size": [0.1, 0.1, 0.1], "fixed": True,
                   "joint": {"axis": [0, 0, 0]}}]}, r"objects\[0\]\.joint\.axis: zero axis"),
    ({"objects": [{"name": "k", "shape": "box", "size": [0.1, 0.1, 0.1], "friction": [1, 0]}]},
     r"objects\[0\]\.(geoms\[0\]\.)?friction: expected 3 numbers"),
    ({"cameras": {"name": "c"}}, r"cameras: expected a list"),
    ({"cameras": [{"name": "robot/wrist", "pos": [1, 0, 1]}]}, r"cameras\[0\]\.name: must be .* not starting"),
    ({"cameras": [{"name": "c", "pos": [1, 0, 1], "lookat": [1, 0, 1]}]}, r"cameras\[0\]\.lookat: equals pos"),
    ({"cameras": [{"name": "c", "pos": [1, 0, 1], "intrinsics": [0, 1, 1, 1]}]}, "fx and fy must be > 0"),
    ({"floor": {"rgba": [0.2, 0.2, 0.2]}}, r"bad\.toml: floor\.rgba: expected 4 numbers"),
    ({"floor": {"rgba": [0.2, 0.2, 1.2, 1]}}, r"bad\.toml: floor\.rgba: expected 4 numbers in \[0, 1\]"),
    ({"floor": {"colour": [0.2, 0.2, 0.2, 1]}}, r"floor\.colour: unknown field \(fields: rgba\)"),
    ({"headlight": {"diffuse": [0.5, -0.1, 0.5]}}, r"headlight\.diffuse: expected 3 numbers in \[0, 1\]"),
    ({"headlight": {"ambient": "bright"}}, r"headlight\.ambient: expected 3 numbers"),
    ({"headlight": {"active": False}}, r"headlight\.active: unknown field \(fields: ambient, diffuse, specular\)"),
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


@pytest.mark.parametrize("change, match", [
    ({"cameras": [{"name": "c", "body": "nowhere", "pos": [0, 0, 0]}]}, "camera 'c': no body 'nowhere'"),
    ({"objects": [{"name": "m", "shape": "mesh", "mesh": "objects/none.obj"}]}, "object 'm': no mesh file"),
    ({"objects": [{"name": "a", "shape": "sphere", "size": [0.02], "randomize": {"xy": [[0, 0], [0.001, 0.001]]}},
                  {"name": "b", "shape": "sphere", "size": [0.02], "randomize": {"xy": [[0, 0], [0.001, 0.001]]}}],
      "randomize": {"min_separation": 0.1}}, "no layout keeps objects 0.1 m apart"),
])
def test_build_errors_name_the_scene(change, match):
    with pytest.raises(SceneError, match=match):
        scene = Scene(scene_from_dict({"name": "x", "robot": {"name": "widowx"}, **change}, "x.toml"))
        scene.reset(mujoco.MjData(scene.model), np.random.default_rng(0))


def test_the_scenes_camera_is_not_a_second_camera_spec():
    """dexvla.data.meta.CameraSpec is a dataset's camera; a scene's is SceneCamera, its size the file's [width,
    height], read in memory as an ImageSize."""
    import dostwins.scene.spec as spec_module
    from dostwins.scene.spec import SceneCamera

    assert not hasattr(spec_module, "CameraSpec")
    cam = SceneCamera(name="c", size=[320, 240])
    assert cam.image_size == ImageSize(height=240, width=320) and str(cam.image_size) == "320x240"
