"""Appearance calibration: the file format applied at render time (colour transforms, light scales), the fit
recovering a known colour transform, gamma and light change from a "real" recording, the CLI, bad inputs."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dostwins.render.twin import TwinRenderer
from dostwins.scene.appearance import Appearance, ColourTransform, LightScales
from dostwins.scene.build import Scene
from dostwins.scene.spec import SceneError, scene_from_dict

SIZE = ImageSize(height=48, width=64)
MATRIX = [[0.8, 0.1, 0.0], [0.05, 0.9, 0.05], [0.0, 0.1, 0.7]]
BIAS = [0.05, 0.02, 0.1]

APPEARANCE = f"""
[lights]
headlight_ambient = 0.5
headlight_diffuse = 1.5
[lights.diffuse]
light0 = 2.0
[cameras.front]
model = "affine"
matrix = {MATRIX}
bias = {BIAS}
[cameras.front.fit]
psnr_before = 12.5
[cameras.wrist]
model = "gamma"
gamma = [1.2, 1.0, 0.8]
gain = [1.0, 0.9, 1.1]
bias = [0.0, 0.01, -0.01]
"""


def _scene(folder, **top) -> Scene:
    cam = {"name": "front", "size": [SIZE.width, SIZE.height], "fovy": 55, "pos": [0.75, 0.0, 1.35],
           "lookat": [-0.05, 0.0, 0.75]}
    data = {"name": "looks", "robot": {"name": "panda"}, "cameras": [cam],
            "objects": [{"name": "cube", "shape": "box", "size": [0.03, 0.03, 0.03], "rgba": [0.1, 0.2, 0.9, 1],
                         "pos": [0.05, 0.05]}], **top}
    return Scene(scene_from_dict(data, source="looks.toml", folder=folder))


def _affine(img: np.ndarray) -> np.ndarray:
    out = img.astype(np.float32) / 255.0 @ np.asarray(MATRIX).T + np.asarray(BIAS)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def test_a_scene_applies_its_appearance_file_at_render_time(tmp_path):
    (tmp_path / "appearance.toml").write_text(APPEARANCE)
    plain, cal = _scene(tmp_path), _scene(tmp_path, appearance="appearance.toml")
    light0 = plain.model.light("light0").id
    np.testing.assert_allclose(cal.model.light_diffuse[light0], 2.0 * plain.model.light_diffuse[light0])
    other = [i for i in range(plain.model.nlight) if i != light0]
    np.testing.assert_array_equal(cal.model.light_diffuse[other], plain.model.light_diffuse[other])
    np.testing.assert_allclose(cal.model.vis.headlight.ambient, 0.5 * plain.model.vis.headlight.ambient)
    np.testing.assert_allclose(cal.model.vis.headlight.diffuse, 1.5 * plain.model.vis.headlight.diffuse)
    assert set(cal.appearance.cameras) == {"front", "robot/wrist"}  # view names -> model cameras
    assert cal.appearance.cameras["front"].fit == {"psnr_before": 12.5}
    sizes = {"front": SIZE, "robot/wrist": SIZE}
    twin = TwinRenderer(cal, sizes)
    data = cal.nominal_data()
    raw = twin.render(data, "front")
    np.testing.assert_array_equal(twin.rgb(data, "front"), _affine(raw))
    lit = TwinRenderer(plain, sizes).render(plain.nominal_data(), "front")
    assert np.abs(raw.astype(int) - lit).mean() > 3  # the lights changed the render itself
    wrist = twin.render(data, "robot/wrist").astype(np.float64) / 255.0
    want = np.array([1.0, 0.9, 1.1]) * wrist ** np.array([1.2, 1.0, 0.8]) + np.array([0.0, 0.01, -0.01])
    got = twin.rgb(data, "robot/wrist").astype(np.float64) / 255.0
    np.testing.assert_allclose(got, np.clip(want, 0, 1), atol=0.6 / 255)


def test_a_reset_jitters_the_calibrated_lights(tmp_path):
    """The scene's randomize.light is relative to the calibrated intensity, and set_light_scales replaces it."""
    (tmp_path / "appearance.toml").write_text(APPEARANCE)
    cal = _scene(tmp_path, appearance="appearance.toml", randomize={"light": 0.2})
    plain = _scene(tmp_path, randomize={"light": 0.2})
    i = plain.model.light("light0").id
    for scene in (cal, plain):
        scene.reset(mujoco.MjData(scene.model), np.random.default_rng(7))
    np.testing.assert_allclose(cal.model.light_diffuse[i], 2.0 * plain.model.light_diffuse[i])
    cal.set_light_scales(LightScales())
    cal.reset(mujoco.MjData(cal.model), np.random.default_rng(7))
    np.testing.assert_allclose(cal.model.light_diffuse, plain.model.light_diffuse)
    np.testing.assert_allclose(cal.model.vis.headlight.ambient, plain.model.vis.headlight.ambient)


def test_the_colour_transform_is_not_applied_to_a_background_photo(tmp_path):
    photo = np.random.default_rng(0).integers(0, 256, (SIZE.height, SIZE.width, 3), dtype=np.uint8)
    Image.fromarray(photo).save(tmp_path / "bg.png")
    (tmp_path / "appearance.toml").write_text(APPEARANCE)
    scene = _scene(tmp_path, appearance="appearance.toml")
    scene.spec.cameras[0].background = str(tmp_path / "bg.png")
    twin = TwinRenderer(scene, {"front": SIZE})
    data = scene.nominal_data()
    out, keep = twin.rgb(data, "front"), twin.foreground(data, "front")
    assert keep.sum() > 50 and (~keep).sum() > 500
    np.testing.assert_array_equal(out[~keep], photo[~keep])
    np.testing.assert_array_equal(out[keep], _affine(twin.render(data, "front"))[keep])


def test_an_appearance_file_round_trips():
    a = Appearance(cameras={"front": ColourTransform(matrix=np.asarray(MATRIX), bias=np.asarray(BIAS),
                                                     fit={"psnr_before": 12.0, "frames": 8, "note": 'a "b"'}),
                            "wrist": ColourTransform(model="gamma", gamma=np.array([1.2, 1.0, 0.8]))},
                   lights=LightScales(0.9, 1.1, {"light0": 1.3, "robot/top": 0.7}), fit={"model": "affine"})
    import tomllib

    from dostwins.scene.appearance import appearance_from_dict

    b = appearance_from_dict(tomllib.loads(a.to_toml()), "x")
    assert b.lights == a.lights and b.fit == a.fit
    for name in a.cameras:
        for k in ("matrix", "bias", "gamma", "gain"):
            np.testing.assert_allclose(getattr(b.cameras[name], k), getattr(a.cameras[name], k), atol=1e-6)
    assert b.cameras["front"].fit == a.cameras["front"].fit


@pytest.mark.parametrize("text, match", [
    ("colour = 1\n", r"a.toml: unknown fields \['colour'\]"),
    ("[lights]\nheadlight = 1\n", r"a.toml: lights.headlight: unknown field"),
    ("[lights]\nheadlight_ambient = -1\n", r"a.toml: lights.headlight_ambient: expected a scale >= 0"),
    ("[lights.diffuse]\nlight0 = 'x'\n", r"a.toml: lights.diffuse.light0: expected a scale"),
    ("[lights.diffuse]\nlamp = 1.0\n", r"a.toml: lights.diffuse.lamp: no light 'lamp' in the scene \(lights: light0"),
    ("[cameras.front]\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\nbias = [0,0,0]\n", r"a.toml: cameras.front.model: "
                                                                             r"expected one of affine, gamma"),
    ("[cameras.front]\nmodel = 'affine'\nmatrix = [[1,0,0],[0,1,0]]\nbias = [0,0,0]\n",
     r"a.toml: cameras.front.matrix: expected 3 rows"),
    ("[cameras.front]\nmodel = 'affine'\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\n", r"a.toml: cameras.front.bias: "
                                                                               r"missing"),
    ("[cameras.front]\nmodel = 'affine'\nmatrix = [[1,0,0],[0,1,0],[0,0,'x']]\nbias = [0,0,0]\n",
     r"a.toml: cameras.front.matrix\[2\]: expected 3 numbers"),
    ("[cameras.front]\nmodel = 'affine'\nmatrix = [[1,0,0],[1,0,0],[0,0,1]]\nbias = [0,0,0]\n",
     r"a.toml: cameras.front.matrix: singular"),
    ("[cameras.front]\nmodel = 'gamma'\ngamma = [1, 1, 0]\ngain = [1, 1, 1]\nbias = [0, 0, 0]\n",
     r"a.toml: cameras.front.gamma: expected 3 numbers in"),
    ("[cameras.front]\nmodel = 'gamma'\ngamma = [1, 1, 1]\ngain = [1, 1, 1]\nbias = [0, 0, 0]\nmatrix = 1\n",
     r"a.toml: cameras.front.matrix: unknown field for model 'gamma'"),
    ("[cameras.side]\nmodel = 'gamma'\ngamma = [1, 1, 1]\ngain = [1, 1, 1]\nbias = [0, 0, 0]\n",
     r"a.toml: cameras.side: no view 'side'"),
    ("[cameras\n", r"a.toml: not valid TOML"),
])
def test_bad_appearance_files_are_one_line_errors_naming_the_field(tmp_path, text, match):
    (tmp_path / "a.toml").write_text(text)
    with pytest.raises(SceneError, match=match) as e:
        _scene(tmp_path, appearance="a.toml")
    assert "\n" not in str(e.value)


def test_a_missing_appearance_file_names_the_scene_field(tmp_path):
    with pytest.raises(SceneError, match=r"looks.toml: appearance: no file 'none.toml' \(tried"):
        _scene(tmp_path, appearance="none.toml")
    with pytest.raises(SceneError, match=r"looks.toml: appearance: must be a file path"):
        _scene(tmp_path, appearance=["x"])
