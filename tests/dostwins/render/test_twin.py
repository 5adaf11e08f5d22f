"""Twin cameras in mesh / splat / hybrid mode: the scene spec, TwinEnv, colour randomization, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dostwins.assets import REPO_ASSETS
from dostwins.cli import main
from dostwins.env import TwinEnv
from dostwins.scene.cameras import project
from dostwins.scene.spec import SceneError, load_scene, scene_from_dict

SCENE = REPO_ASSETS / "scenes" / "pick_cube.toml"


def _cube_pixel(env: TwinEnv) -> tuple[int, int]:
    cam = env.model.camera("front").id
    w, h = env.views["front"][1]
    u, v = project(env.model, env.data, cam, w, h, env.data.xpos[env.model.body("cube").id][None])[0]
    return int(v), int(u)


def test_splat_mode_through_the_env_follows_colour_randomization():
    env = TwinEnv("pick_cube", render_mode="splat", image_size=(96, 96))
    seen = {}
    for seed in range(6):
        obs = env.reset(seed=seed)
        img = obs["images"]["front"]
        assert img.shape == (96, 96, 3) and img.dtype == np.uint8
        rgba = tuple(np.round(env.model.geom_rgba[env.model.body("cube").geomadr[0]][:3], 2))
        r, c = _cube_pixel(env)
        seen[rgba] = img[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3).mean(0)
    assert len(seen) >= 2  # several cube colours were drawn
    for rgba, pixel in seen.items():  # the cube's pixels have its colour's dominant channel
        assert int(np.argmax(pixel)) == int(np.argmax(rgba)), (rgba, pixel)


def test_made_splats_are_lit_each_frame():
    """In splat mode the rasterizer lights the splats made from meshes from their normals, at the bodies'
    current poses: the same image as colours baked at that pose (MadeSplats.lit), and not the image of colours
    baked at the nominal pose once the cube has turned."""
    import mujoco

    from dostwins.render.raster import SplatRasterizer
    from dostwins.render.twin import TwinRenderer, camera_views, mesh_splats

    scene = TwinEnv("pick_cube", render_mode="mesh", image_size=(64, 64)).scene
    size = (64, 64)
    twin = TwinRenderer(scene, {"front": size}, "splat")
    made = mesh_splats(scene, list(range(scene.model.nbody)))
    cam = scene.model.camera("front").id

    def baked(splats, data):
        f = SplatRasterizer(splats, body=made.body, device="cpu").render(
            camera_views(scene.model, data, cam, *size), *size, body_pos=data.xpos, body_quat=data.xquat)
        return f.rgb_uint8()[0].astype(float)

    data = scene.nominal_data()
    np.testing.assert_allclose(twin.rgb(data, "front"), baked(made.lit(scene), data), atol=1.0)
    adr = scene.model.jnt_qposadr[scene.model.body("cube").jntadr[0]]
    data.qpos[adr + 3:adr + 7] = [np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0, 0.0]  # 45 degrees about x
    mujoco.mj_forward(scene.model, data)
    now = twin.rgb(data, "front").astype(float)
    np.testing.assert_allclose(now, baked(made.lit(scene, data), data), atol=1.0)
    assert np.abs(now - baked(made.lit(scene), data)).max() > 10  # the nominal shading would be wrong here
    scene.model.light_diffuse[:] *= 0.3  # what a scene's light randomization does between episodes
    np.testing.assert_allclose(twin.rgb(data, "front"), baked(made.lit(scene, data), data), atol=1.0)
    assert np.abs(twin.rgb(data, "front").astype(float) - now).max() > 10


def test_hybrid_without_scans_is_the_mesh_render():
    mesh = TwinEnv("pick_cube", render_mode="mesh", image_size=(64, 64))
    hybrid = TwinEnv("pick_cube", render_mode="hybrid", image_size=(64, 64))
    a, b = mesh.reset(seed=1)["images"]["front"], hybrid.reset(seed=1)["images"]["front"]
    np.testing.assert_array_equal(a, b)


def test_scene_spec_checks_modes_and_splats():
    data = load_scene(SCENE)
    base = {"name": "s", "cameras": [{"name": "c", "pos": [1, 0, 1], "lookat": [0, 0, 0]}]}
    with pytest.raises(SceneError, match=r"cameras\[0\].mode"):
        scene_from_dict({**base, "cameras": [{**base["cameras"][0], "mode": "raytrace"}]})
    with pytest.raises(SceneError, match=r"splats\[0\].path"):
        scene_from_dict({**base, "splats": [{"path": "x.obj"}]})
    with pytest.raises(SceneError, match=r"splats\[0\].body"):
        scene_from_dict({**base, "splats": [{"path": "x.ply", "body": "nothing"}]})
    with pytest.raises(SceneError, match=r"splats\[0\].frame"):
        scene_from_dict({**base, "splats": [{"path": "x.ply", "frame": "camera"}]})
    assert data.cameras[0].mode == "mesh"


def test_a_missing_scan_file_is_a_scene_error(tmp_path):
    text = SCENE.read_text() + '\n[[splats]]\npath = "/nonexistent/cell.ply"\nbody = "world"\n'
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(SceneError, match=r"splats\[0\].path: .*no such file"):
        TwinEnv("pick_cube", scene=str(tmp_path / "s.toml"), render_mode="hybrid")


def test_render_cli_writes_rgb_and_depth(tmp_path, capsys):
    out, depth = tmp_path / "f.png", tmp_path / "d.png"
    assert main(["render", "pick_cube", "--mode", "splat", "--size", "80", "60", "--out", str(out),
                 "--depth", str(depth)]) == 0
    rgb, d = np.asarray(Image.open(out)), np.asarray(Image.open(depth))
    assert rgb.shape == (60, 80, 3) and d.shape == (60, 80) and d.dtype == np.uint16
    table = d[45, 40]  # the table in front of the camera, about a metre away
    assert 500 < table < 2000
    assert "splat render of 'front'" in capsys.readouterr().out
    assert main(["render", "pick_cube", "--camera", "nope", "--out", str(out)]) == 2
    assert "no camera 'nope'" in capsys.readouterr().err
