"""Twin cameras in mesh / splat / hybrid mode: the scene spec, TwinEnv, colour randomization, the CLI."""

from __future__ import annotations

import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.cli import main
from dostwins.env import TwinEnv
from dostwins.render.twin import NO_DEPTH, TwinRenderer
from dostwins.scene.build import Scene
from dostwins.scene.cameras import project
from dostwins.scene.spec import SceneError, load_scene, scene_from_dict

SCENE = REPO_ASSETS / "scenes" / "pick_cube.toml"


def _cube_pixel(env: TwinEnv) -> tuple[int, int]:
    cam = env.model.camera("front").id
    size = env.views["front"][1]
    w, h = size.width, size.height
    u, v = project(env.model, env.data, cam, w, h, env.data.xpos[env.model.body("cube").id][None])[0]
    return int(v), int(u)


def test_splat_mode_through_the_env_follows_colour_randomization():
    """Each episode's cube colour shows in splat mode as in mesh mode (the first episode's included: the splats'
    colours scale from the rgba they were made with, not from the first one rendered)."""
    size = ImageSize(height=96, width=96)
    env = TwinEnv("pick_cube", render_mode="splat", image_size=size)
    mesh = TwinEnv("pick_cube", render_mode="mesh", image_size=size)
    seen = set()
    for seed in (1, 0, 2, 3):
        obs = env.reset(seed=seed)
        ref = mesh.reset(seed=seed)["images"]["front"].astype(np.float64)
        img = obs["images"]["front"]
        assert img.shape == (96, 96, 3) and img.dtype == np.uint8
        seen.add(tuple(np.round(env.model.geom_rgba[env.model.body("cube").geomadr[0]][:3], 2)))
        r, c = _cube_pixel(env)
        got, want = (x[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3).mean(0) for x in (img.astype(np.float64), ref))
        assert np.abs(got - want).max() < 12.0, (seed, got, want)
    assert len(seen) >= 2  # several cube colours were drawn


def test_made_splats_are_lit_each_frame():
    """In splat mode the rasterizer lights the splats made from meshes each frame, at the bodies' current poses and
    with the scene's current lights, as MuJoCo lights the meshes: the splat render stays the mesh render when the
    cube turns and when the lights dim, and the colours baked once at the nominal pose (MadeSplats.lit, what
    renderers without lighting get) are the Gouraud colours there but would be wrong on the turned cube."""
    from dostwins.calib.appearance import psnr
    from dostwins.render.lighting import light_rows
    from dostwins.render.twin import mesh_splats

    scene = TwinEnv("pick_cube", render_mode="mesh", image_size=ImageSize(height=64, width=64)).scene
    size = ImageSize(height=64, width=64)
    twin = TwinRenderer(scene, {"front": size}, "splat")
    mesh = TwinRenderer(scene, {"front": size}, "mesh")
    data = scene.nominal_data()
    assert psnr([twin.rgb(data, "front")], [mesh.rgb(data, "front")]) > 40.0
    before = twin.rgb(data, "front").astype(float)
    adr = scene.model.jnt_qposadr[scene.model.body("cube").jntadr[0]]
    data.qpos[adr + 3:adr + 7] = [np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0, 0.0]  # 45 degrees about x
    mujoco.mj_forward(scene.model, data)
    now = twin.rgb(data, "front")
    assert psnr([now], [mesh.rgb(data, "front")]) > 40.0
    assert np.abs(now.astype(float) - before).max() > 10  # the cube turned
    scene.model.light_diffuse[:] *= 0.3  # what a scene's light randomization does between episodes
    dim = twin.rgb(data, "front")
    assert psnr([dim], [mesh.rgb(data, "front")]) > 40.0
    assert np.abs(dim.astype(float) - now).max() > 10
    scene.model.light_diffuse[:] /= 0.3
    # baked colours: the interpolated vertex colours at the splats' centres, for the pose they are baked at
    made = mesh_splats(scene, list(range(scene.model.nbody)), cameras={"front": size})
    cube = made.geom == scene.model.body("cube").geomadr[0]
    rows, ambient = light_rows(scene.model, data)
    cam = scene.model.camera("front").id
    eye, forward = data.cam_xpos[cam], -data.cam_xmat[cam].reshape(3, 3)[:, 2]
    lit = made.gouraud.lit_vertices(data.xpos, data.xmat, rows, ambient, eye, forward)
    want = made.gouraud.at_centres(lit)[cube]
    assert np.abs(made.lit(scene, data, "front").rgb[cube] - want).max() < 1e-5
    assert np.abs(made.lit(scene, None, "front").rgb[cube] - want).max() > 0.05
    twin.close()
    mesh.close()


def test_hybrid_without_scans_is_the_mesh_render():
    mesh = TwinEnv("pick_cube", render_mode="mesh", image_size=ImageSize(height=64, width=64))
    hybrid = TwinEnv("pick_cube", render_mode="hybrid", image_size=ImageSize(height=64, width=64))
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
    assert "no view 'nope'" in capsys.readouterr().err


def test_render_cli_takes_the_view_names_datasets_use(tmp_path, capsys):
    """`--camera wrist`, as datasets and `dostwins tasks -v` name the view; the model's name still works."""
    by_view, by_model = tmp_path / "v.png", tmp_path / "m.png"
    assert main(["render", "pick_cube", "--camera", "wrist", "--size", "48", "32", "--out", str(by_view)]) == 0
    assert "48x32 mesh render of 'wrist' (robot/wrist)" in capsys.readouterr().out
    assert main(["render", "pick_cube", "--camera", "robot/wrist", "--size", "48", "32", "--out", str(by_model)]) == 0
    a, b = np.asarray(Image.open(by_view)), np.asarray(Image.open(by_model))
    assert a.shape == (32, 48, 3) and a.std() > 5 and np.array_equal(a, b)


SKY = """name = "sky"
[robot]
name = "panda"
[[cameras]]
name = "up"
size = [40, 30]
pos = [0.0, 0.0, 2.0]
lookat = [0.0, 0.0, 3.0]
up = [1.0, 0.0, 0.0]
"""


def test_depth_where_nothing_is_seen_is_zero_in_every_mode(tmp_path, capsys):
    """A camera looking at the empty sky: its depth is 0 ("no data") as a mesh render and as a splat render (the
    mesh renderer's far plane used to come out as 65535 mm). The splat render runs in a fresh process, which
    also shows that Warp starts without its banner (DOSTWINS_VERBOSE=1 shows it)."""
    scene = tmp_path / "sky.toml"
    scene.write_text(SKY)
    depth = {}
    assert main(["render", str(scene), "--mode", "mesh", "--out", str(tmp_path / "m.png"), "--depth",
                 str(tmp_path / "m_depth.png")]) == 0
    assert "0 where nothing is seen" in capsys.readouterr().out
    env = {k: v for k, v in os.environ.items() if k != "DOSTWINS_VERBOSE"}

    def splat_render(**extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "dostwins", "render", str(scene), "--mode", "splat", "--device",
                               "cpu", "--out", str(tmp_path / "s.png"), "--depth", str(tmp_path / "s_depth.png")],
                              capture_output=True, text=True, timeout=300, env={**env, **extra})

    res = splat_render()
    assert res.returncode == 0, res.stderr
    assert "Warp" not in res.stdout + res.stderr, res.stdout + res.stderr
    assert res.stderr == "" and res.stdout.splitlines()[0].startswith(f"{tmp_path / 's.png'}: 40x30 splat render")
    loud = splat_render(DOSTWINS_VERBOSE="1")
    assert loud.returncode == 0 and "Warp" in loud.stdout + loud.stderr  # what the quiet run left out
    for mode in ("m", "s"):
        depth[mode] = np.asarray(Image.open(tmp_path / f"{mode}_depth.png"))
        assert depth[mode].shape == (30, 40) and depth[mode].dtype == np.uint16
        assert int(depth[mode].max()) == 0, (mode, int(depth[mode].max()))
    sky = Scene(load_scene(scene))  # the renderer's own depth, in metres: NO_DEPTH there too
    data = mujoco.MjData(sky.model)
    mujoco.mj_forward(sky.model, data)
    assert np.all(TwinRenderer(sky, {"up": ImageSize(height=30, width=40)}, "mesh").depth(data, "up") == NO_DEPTH)
    assert NO_DEPTH == 0.0
