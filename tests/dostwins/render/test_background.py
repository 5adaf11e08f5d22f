"""Green screen: a camera's background photo shows where the twin sees no robot or object, the twin's render
where it does (checked pixel by pixel through the mesh segmentation), in mesh and splat mode; bad inputs."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.env import TwinEnv
from dostwins.render.twin import TwinRenderer
from dostwins.scene.build import Scene
from dostwins.scene.cameras import project
from dostwins.scene.spec import SceneError, scene_from_dict

SIZE = ImageSize(height=48, width=64)


def _photo(path, size: ImageSize = SIZE, seed: int = 0) -> np.ndarray:
    """A 'photo' no render looks like: noise."""
    img = np.random.default_rng(seed).integers(0, 256, (size.height, size.width, 3), dtype=np.uint8)
    Image.fromarray(img).save(path)
    return img


def _scene(folder, **camera) -> Scene:
    cam = {"name": "front", "size": [SIZE.width, SIZE.height], "fovy": 55, "pos": [0.75, 0.0, 1.35],
           "lookat": [-0.05, 0.0, 0.75], **camera}
    data = {"name": "green", "robot": {"name": "panda"}, "cameras": [cam],
            "objects": [{"name": "cube", "shape": "box", "size": [0.03, 0.03, 0.03], "rgba": [0.1, 0.2, 0.9, 1],
                         "pos": [0.05, 0.05]}]}
    return Scene(scene_from_dict(data, source="green.toml", folder=folder))


def _data(scene: Scene) -> mujoco.MjData:
    data = scene.nominal_data()
    mujoco.mj_forward(scene.model, data)
    return data


def _cube_pixel(scene: Scene, data: mujoco.MjData) -> tuple[int, int]:
    u, v = project(scene.model, data, scene.model.camera("front").id, SIZE.width, SIZE.height,
                   data.xpos[scene.model.body("cube").id][None])[0]
    return int(v), int(u)


def _check_composite(scene: Scene, mode: str, photo: np.ndarray, foreground: set[str]) -> None:
    data = _data(scene)
    twin = TwinRenderer(scene, {"front": SIZE}, mode, device="cpu")
    out, plain = twin.rgb(data, "front"), twin.render(data, "front")
    seg = twin.segmentation(data, "front")
    body = np.where(seg >= 0, scene.model.geom_bodyid[np.maximum(seg, 0)], -1)
    names = np.array([scene.model.body(b).name for b in range(scene.model.nbody)] + [""])[body]
    robot = np.char.startswith(names, "robot/")
    cube = names == "cube"
    keep = (robot if "robot" in foreground else False) | (cube if "cube" in foreground else False)
    assert robot.sum() > 50 and cube.sum() > 4 and (~(robot | cube)).sum() > 500  # the view sees all three
    np.testing.assert_array_equal(out[keep], plain[keep])  # robot (and cube) as rendered
    np.testing.assert_array_equal(out[~keep], photo[~keep])  # the photo everywhere else
    np.testing.assert_array_equal(twin.foreground(data, "front"), keep)
    r, c = _cube_pixel(scene, data)
    if "cube" in foreground:  # the cube's blue, not the photo's noise
        assert out[r, c, 2] > out[r, c, 0] + 40, out[r, c]
    else:
        np.testing.assert_array_equal(out[r, c], photo[r, c])
    assert not np.array_equal(plain[~keep], photo[~keep])  # the render alone differs there: the mask did it


def test_the_photo_shows_where_no_robot_or_object_is_in_mesh_mode(tmp_path):
    photo = _photo(tmp_path / "front_empty.png")
    scene = _scene(tmp_path, background="front_empty.png")  # beside the scene file
    assert scene.spec.cameras[0].background == str(tmp_path / "front_empty.png")
    _check_composite(scene, "mesh", photo, {"robot", "cube"})


def test_foreground_names_what_is_drawn_over_the_photo(tmp_path):
    photo = _photo(tmp_path / "bg.png")
    _check_composite(_scene(tmp_path, background="bg.png", foreground=["robot"]), "mesh", photo, {"robot"})


def test_the_photo_shows_in_splat_mode_too(tmp_path):
    photo = _photo(tmp_path / "bg.png")
    _check_composite(_scene(tmp_path, background="bg.png"), "splat", photo, {"robot", "cube"})


def test_a_camera_rendered_at_another_size_gets_the_photo_resized(tmp_path):
    """Through TwinEnv, a scene file with a background and a --size unlike the camera's."""
    text = (REPO_ASSETS / "scenes" / "pick_cube.toml").read_text().replace(
        'size = [224, 224]', f'size = [{SIZE.width}, {SIZE.height}]\nbackground = "bg.png"')
    (tmp_path / "s.toml").write_text(text)
    photo = _photo(tmp_path / "bg.png")
    small = ImageSize(height=24, width=32)
    env = TwinEnv("pick_cube", scene=str(tmp_path / "s.toml"), image_size=small, views=("front",))
    img = env.reset(seed=0)["images"]["front"]
    back = ~env.renderer.foreground(env.data, "front")
    assert img.shape == (24, 32, 3) and back.sum() > 300
    resized = np.asarray(Image.fromarray(photo).resize((32, 24), Image.BILINEAR))
    np.testing.assert_array_equal(img[back], resized[back])


def test_bad_backgrounds_are_one_line_errors_naming_the_field(tmp_path):
    with pytest.raises(SceneError, match=r"green.toml: cameras\[0\].background: no file 'nothere.png' \(tried"):
        _scene(tmp_path, background="nothere.png")
    (tmp_path / "text.png").write_text("not a picture")
    with pytest.raises(SceneError, match=r"cameras\[0\].background: cannot read .*text.png as an image") as e:
        TwinRenderer(_scene(tmp_path, background="text.png"), {"front": SIZE})
    assert "\n" not in str(e.value)
    _photo(tmp_path / "big.png", ImageSize(height=48, width=80))
    with pytest.raises(SceneError, match=r"cameras\[0\].background: .*big.png is 80x48 pixels, the camera's size "
                                         r"is 64x48"):
        TwinRenderer(_scene(tmp_path, background="big.png"), {"front": SIZE})
    _photo(tmp_path / "bg.png")
    with pytest.raises(SceneError, match=r"cameras\[0\].foreground: 'basket' is neither \"robot\" nor an object"):
        _scene(tmp_path, background="bg.png", foreground=["robot", "basket"])
    with pytest.raises(SceneError, match=r"cameras\[0\].foreground: only a camera with a background"):
        _scene(tmp_path, foreground=["robot"])
    with pytest.raises(SceneError, match=r"cameras\[0\].background: must be an image file path"):
        _scene(tmp_path, background=3)
