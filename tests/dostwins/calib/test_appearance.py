"""Appearance calibration: the file format applied at render time (colour transforms, light scales), the fit
recovering a known colour transform, gamma and light change from a "real" recording, the CLI, bad inputs."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dexvla.data.reader import DexdataReader
from dexvla.data.video import VideoEncoder
from dostwins.assets import REPO_ASSETS
from dostwins.cli import main
from dostwins.env import TwinEnv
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


# ------------------------------------------------------------------------------------------------ the fit
REC = ImageSize(height=96, width=128)  # big enough for flat regions of every colour in view
KNOWN = ColourTransform(matrix=np.array([[0.7, 0.15, 0.0], [0.1, 0.8, 0.1], [0.0, 0.2, 0.6]]),
                        bias=np.array([0.1, 0.05, 0.15]))
GAMMA = ColourTransform(model="gamma", gamma=np.array([1.6, 1.0, 0.7]), gain=np.array([0.9, 1.0, 0.8]),
                        bias=np.array([0.05, 0.0, 0.1]))
REAL_LOOK = f"""
[lights]
headlight_ambient = 0.6
[lights.diffuse]
light0 = 1.8
[cameras.front]
model = "affine"
matrix = {KNOWN.matrix.tolist()}
bias = {KNOWN.bias.tolist()}
[cameras.wrist]
model = "affine"
matrix = {KNOWN.matrix.tolist()}
bias = {KNOWN.bias.tolist()}
"""


def _colourful_scene(folder: Path) -> Path:
    """pick_cube with four coloured blocks in view (colour transforms need colours to be determined)."""
    text = (REPO_ASSETS / "scenes" / "pick_cube.toml").read_text()
    blocks = [([0.9, 0.1, 0.1, 1], -0.32), ([0.1, 0.8, 0.15, 1], 0.32), ([0.1, 0.2, 0.9, 1], -0.2),
              ([0.95, 0.85, 0.1, 1], 0.2)]
    for i, (rgba, y) in enumerate(blocks):
        text += (f'\n[[objects]]\nname = "block{i}"\nshape = "box"\nsize = [0.05, 0.05, 0.03]\nfixed = true\n'
                 f'rgba = {rgba}\npos = [-0.2, {y}]\n')
    path = folder / "cell.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def cell(tmp_path_factory) -> tuple[Path, Path]:
    """(scene file, a twin recording in it: one pick_cube episode, sim lines, 128x96 front and wrist views)."""
    from dostwins.collect import CollectConfig, collect

    folder = tmp_path_factory.mktemp("cell")
    scene = _colourful_scene(folder)
    rep = collect(CollectConfig(task="pick_cube", episodes=1, image_size=REC, scene=str(scene)), folder / "twin",
                  progress=False)
    assert rep.succeeded == 1, rep.failures
    return scene, folder / "twin"


def _reencode(src: Path, dst: Path, frame) -> Path:  # noqa: ANN001 - frame(t, view, image) -> image
    """A copy of dataset ``src`` whose videos are ``frame`` of each recorded frame, encoded again."""
    shutil.copytree(src, dst)
    reader = DexdataReader(src, write_cache=False)
    n = len(reader.table(0))
    for cam in reader.meta.cameras:
        frames = reader.frames(0, cam.key, list(range(n)))
        with VideoEncoder(dst / "video" / cam.name / "ep_000000.mp4", cam.width, cam.height, reader.meta.fps) as enc:
            for t, img in enumerate(frames):
                enc.write(frame(t, cam.name, img))
    reader.close()
    return dst


def _as_lit(src: Path, dst: Path, scene: Path, look: str) -> Path:
    """A copy of dataset ``src`` whose videos are the twin at each recorded state in ``scene`` with the appearance
    ``look`` (other lights, a colour transform): a "real" cell whose appearance is known."""
    (scene.parent / "real_look.toml").write_text(look)
    real_scene = scene.parent / "real_cell.toml"
    real_scene.write_text('appearance = "real_look.toml"\n' + scene.read_text())
    env = TwinEnv("pick_cube", scene=str(real_scene), image_size=REC, views=("front", "wrist"))
    reader = DexdataReader(src, write_cache=False)
    table = reader.table(0)
    env.reset(seed=reader.meta.episodes["ep_000000"]["seed"])
    shown = []
    for t in range(len(table)):
        env.set_sim_state(table.line(t)["sim"])
        shown.append(env.observation()["images"])
    env.close()
    reader.close()
    return _reencode(src, dst, lambda t, view, img: shown[t][view])


def test_the_fit_recovers_a_known_colour_transform(cell, tmp_path, capsys):
    """A 'real' recording: the twin's own videos through a known affine transform, encoded again. The CLI's fit
    recovers the transform (up to what the codec itself shifts) and lifts PSNR far above the uncalibrated twin's,
    on held-out frames too; the file it writes is one a scene can name."""
    scene, twin = cell
    real = _reencode(twin, tmp_path / "real", lambda t, view, img: KNOWN.apply(img))
    out = tmp_path / "cal" / "appearance.toml"
    assert main(["calibrate", "appearance", str(real / "jsonl" / "ep_000000.jsonl"), "--scene", str(scene),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "PSNR dB before -> after" in printed and 'appearance = "' in printed
    a = Appearance.load(out)
    assert set(a.cameras) == {"front", "wrist"} and a.fit["frames"] == 9 and a.fit["heldout_frames"] == 3
    for view, t in a.cameras.items():
        np.testing.assert_allclose(t.matrix, KNOWN.matrix, atol=0.05, err_msg=view)
        np.testing.assert_allclose(t.bias, KNOWN.bias, atol=0.02, err_msg=view)
        assert t.fit["psnr_after"] > t.fit["psnr_before"] + 8, (view, t.fit)
        assert t.fit["psnr_after_heldout"] > t.fit["psnr_before_heldout"] + 8, (view, t.fit)
        assert f"{t.fit['psnr_before']:.2f} -> {t.fit['psnr_after']:.2f}" in printed


def test_the_gamma_model_recovers_a_known_gamma(cell, tmp_path):
    from dostwins.calib.appearance import fit_appearance
    from dostwins.calib.twin_frames import TwinAtStates, open_episodes

    scene, twin = cell
    real = _reencode(twin, tmp_path / "real", lambda t, view, img: GAMMA.apply(img))
    states = TwinAtStates(open_episodes([real]), scene)
    try:
        fit = fit_appearance(states, states.draw(["front", "wrist"], 8, 60, 0.25), "gamma", progress=False)
    finally:
        states.close()
    for view, c in fit.cameras.items():
        t = c.transform
        assert t.model == "gamma"
        # gain, gamma and bias trade off against each other where a channel's values span little: the curves
        # must agree over the range (5% to 95% of the channel), and the gammas roughly
        grid = np.linspace(0.05, 0.95, 19)[:, None].repeat(3, axis=1)
        np.testing.assert_allclose(t.apply_float(grid), GAMMA.apply_float(grid), atol=0.03, err_msg=view)
        np.testing.assert_allclose(t.gamma, GAMMA.gamma, rtol=0.2, err_msg=view)
        assert c.psnr_after > c.psnr_before + 6, (view, c.summary())


def test_fitting_the_lights_does_what_a_colour_transform_cannot(cell, tmp_path):
    """A 'real' cell with other lights (key light x1.8, headlight ambient x0.6) and a colour transform: the colour
    transform alone leaves the shading wrong; a short light search (a few renders) gains several dB on it."""
    from dostwins.calib.appearance import fit_appearance
    from dostwins.calib.twin_frames import TwinAtStates, open_episodes

    scene, twin = cell
    real = _as_lit(twin, tmp_path / "real", scene, REAL_LOOK)
    states = TwinAtStates(open_episodes([real]), scene)
    try:
        samples = states.draw(["front"], 4, 60, 0.25)
        colour = fit_appearance(states, samples, progress=False)
        lit = fit_appearance(states, samples, lights=True, evals=12, progress=False)
    finally:
        states.close()
    assert colour.evaluations == 0 and 1 <= lit.evaluations <= 12 and len(lit.costs) == lit.evaluations + 1
    assert lit.cameras["front"].psnr_after > colour.cameras["front"].psnr_after + 2, (
        colour.cameras["front"].summary(), lit.cameras["front"].summary())
    assert lit.appearance.lights.diffuse["light0"] > lit.appearance.lights.headlight_ambient  # the key light up


@pytest.mark.slow
def test_the_light_search_recovers_the_light_ratios(cell, tmp_path):
    """The full search: the key light's ratio to the lights left as they were (headlight diffuse, the robot
    model's light) within 15% of the true 1.8, the headlight's ambient (the least determined: it brightens every
    surface by its own colour, much as the colour transform does) within 30%, and PSNR from under 20 dB to over 31
    on held-out frames (35 measured: about what the codec leaves at this size)."""
    from dostwins.calib.appearance import fit_appearance
    from dostwins.calib.twin_frames import TwinAtStates, open_episodes

    scene, twin = cell
    real = _as_lit(twin, tmp_path / "real", scene, REAL_LOOK)
    states = TwinAtStates(open_episodes([real]), scene)
    try:
        fit = fit_appearance(states, states.draw(["front", "wrist"], 12, 60, 0.25), lights=True, evals=60,
                             progress=False)
    finally:
        states.close()
    lt = fit.appearance.lights
    assert lt.diffuse["light0"] / lt.headlight_diffuse == pytest.approx(1.8, rel=0.15), lt
    assert lt.diffuse["light0"] / lt.diffuse["robot/top"] == pytest.approx(1.8, rel=0.15), lt
    assert lt.headlight_ambient / lt.headlight_diffuse == pytest.approx(0.6, rel=0.3), lt
    for view, c in fit.cameras.items():
        assert c.psnr_after_heldout > 31 and c.psnr_before_heldout < 20, (view, c.summary())


def test_bad_calibration_inputs_are_one_line_errors(cell, tmp_path, capsys):
    scene, twin = cell
    ep = str(twin / "jsonl" / "ep_000000.jsonl")
    base = ["calibrate", "appearance", ep, "--scene", str(scene)]
    cases = [
        (["--out", str(tmp_path / "a.json")], r"--out .*a.json: an appearance file is a .toml"),
        (["--out", str(tmp_path / "a.toml"), "--views", "side"], r"--views: 'side' is not a recorded camera"),
        (["--out", str(tmp_path / "a.toml"), "--holdout", "1.5"], r"holdout must be in \[0, 1\)"),
        (["--out", str(tmp_path / "a.toml"), "--frames", "0"], r"frames must be >= 1"),
    ]
    for extra, match in cases:
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert re.search(match, err) and err.count("\n") == 1, err
    assert main(["calibrate", "appearance", str(tmp_path / "none.jsonl"), "--scene", str(scene), "--out",
                 str(tmp_path / "a.toml")]) == 2
    assert "none.jsonl: no such episode file" in capsys.readouterr().err
    # a recording from outside the twin (no collect section: its cameras are as recorded) whose front camera the
    # scene renders at another size
    other = tmp_path / "other"
    shutil.copytree(twin, other)
    meta = json.loads((other / "meta.json").read_text())
    del meta["collect"]
    (other / "meta.json").write_text(json.dumps(meta))
    small = scene.parent / "small.toml"
    small.write_text(scene.read_text().replace("size = [224, 224]", "size = [64, 48]"))
    assert main(["calibrate", "appearance", str(other / "jsonl" / "ep_000000.jsonl"), "--scene", str(small),
                 "--out", str(tmp_path / "a.toml")]) == 2
    err = capsys.readouterr().err
    assert "cameras[0] 'front': recorded at 128x96" in err and err.count("\n") == 1, err
    assert not (tmp_path / "a.toml").exists()


def test_under_a_background_photo_only_the_drawn_pixels_are_fitted(cell, tmp_path):
    """A camera with a green-screen photo: the 'real' frames are the photo with the robot and objects drawn over
    it through a known transform; the fit uses only the pixels the twin draws (the photo's are the real camera's
    already) and the transform is not applied to the photo when PSNR is measured."""
    from dostwins.calib.appearance import fit_appearance
    from dostwins.calib.twin_frames import TwinAtStates, open_episodes

    scene, twin = cell
    yy, xx = np.mgrid[0:REC.height, 0:REC.width]  # a smooth photo (noise would be the codec's worst case)
    photo = np.stack([60 + xx, 80 + yy, 200 - xx], axis=-1).clip(0, 255).astype(np.uint8)
    Image.fromarray(photo).save(scene.parent / "front_empty.png")
    green = scene.parent / "green.toml"
    green.write_text(scene.read_text().replace("size = [224, 224]", f"size = [{REC.width}, {REC.height}]\n"
                                               f'background = "front_empty.png"'))
    look = f'[cameras.front]\nmodel = "affine"\nmatrix = {KNOWN.matrix.tolist()}\nbias = {KNOWN.bias.tolist()}\n'
    real = _as_lit(twin, tmp_path / "real", green, look)
    states = TwinAtStates(open_episodes([real]), green)
    try:
        samples = states.draw(["front"], 8, 60, 0.25)
        drawn = sum(int(f["front"].mask.sum()) for f, s in zip(states.render(samples, LightScales()), samples)
                    if not s.holdout)
        fit = fit_appearance(states, samples, progress=False)
    finally:
        states.close()
    c = fit.cameras["front"]
    assert 0 < c.pixels <= drawn < 0.6 * c.frames * REC.height * REC.width  # the photo's pixels are not fitted
    np.testing.assert_allclose(c.transform.matrix, KNOWN.matrix, atol=0.08)
    np.testing.assert_allclose(c.transform.bias, KNOWN.bias, atol=0.04)
    assert c.psnr_after > c.psnr_before + 4 and c.psnr_after > 30, c.summary()


def test_the_hint_names_paths_as_a_scene_resolves_them(tmp_path):
    """The 'name it in' line gives the file relative to the scene's folder, else to the repository root (where scene
    paths are looked up), and never tells a lab to edit a scene the project ships."""
    from dostwins.assets import REPO_ASSETS
    from dostwins.scene.paths import scene_path_text

    assert scene_path_text(tmp_path / "cell" / "a.toml", tmp_path) == "cell/a.toml"
    repo = REPO_ASSETS.parent
    assert scene_path_text(repo / "calibration" / "c" / "a.toml", tmp_path) == "calibration/c/a.toml"
    assert scene_path_text(Path("/nowhere/a.toml"), tmp_path) == "/nowhere/a.toml"
