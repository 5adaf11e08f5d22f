"""A lab's twin from its own files: robot-mounted cameras take calibrations, and a scene's relative calibration
paths are found beside the scene file from any working directory."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.geometry import quat_to_mat
from dostwins.render.mesh import MeshRenderer
from dostwins.scene.build import Scene
from dostwins.scene.cameras import intrinsics_matrix
from dostwins.scene.spec import SceneError, load_scene, scene_from_dict

REPO = REPO_ASSETS.parent
QUAT = (np.array([0.6, 0.4, -0.3, -0.62]) / np.linalg.norm([0.6, 0.4, -0.3, -0.62])).tolist()
WRIST = (f"size = [96, 72]\nintrinsics = [80.5, 79.0, 49.2, 35.1]\npos = [0.05, -0.01, 0.04]\nquat = {QUAT}\n")
FRONT = "size = [64, 48]\nintrinsics = [70.0, 69.0, 31.0, 25.0]\npos = [0.8, 0.05, 1.3]\nlookat = [0, 0, 0.75]\n"


def scene_file(folder, robot: str, extra: str = "") -> str:
    path = folder / "cell.toml"
    path.write_text(f'name = "cell"\n[robot]\nname = "{robot}"\n{extra}\n'
                    '[[cameras]]\nname = "front"\nsize = [64, 48]\npos = [0.8, 0.0, 1.3]\nlookat = [0, 0, 0.75]\n')
    return path


def pose_in_mount_frame(m: mujoco.MjModel, d: mujoco.MjData, cam: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera's pose relative to the body it is mounted on, from the simulated world poses."""
    body = m.cam_bodyid[cam]
    R_body = d.xmat[body].reshape(3, 3)
    return R_body.T @ (d.cam_xpos[cam] - d.xpos[body]), R_body.T @ d.cam_xmat[cam].reshape(3, 3)


@pytest.mark.parametrize("robot, key, camera, mount", [
    ("panda", "wrist", "robot/wrist", "robot/hand"),  # a camera the project mounts on the hand
    ("widowx", "wrist", "robot/cam", "robot/link_6"),  # the model's own D405, by its view name
    ("aloha", "left_wrist", "robot/left_wrist", "robot/vx300s_left/gripper_link"),  # one that tracked a target
    ("ur5e", "2f85/cam", "robot/2f85/cam", "robot/2f85/hand"),  # by its model name; oriented by xyaxes there
])
def test_a_robot_camera_takes_its_calibration_file(tmp_path, robot, key, camera, mount):
    (tmp_path / "wrist.toml").write_text(WRIST)
    plain = Scene(load_scene(scene_file(tmp_path, robot)))
    scene = Scene(load_scene(scene_file(tmp_path, robot, f'[robot.cameras."{key}"]\ncalibration = "wrist.toml"\n')))
    m, d = scene.model, mujoco.MjData(scene.model)
    scene.reset(d, np.random.default_rng(0))
    c = m.camera(camera).id
    assert m.body(m.cam_bodyid[c]).name == mount
    np.testing.assert_allclose(intrinsics_matrix(m, c, 96, 72)[[0, 1, 0, 1], [0, 1, 2, 2]], [80.5, 79.0, 49.2, 35.1],
                               atol=1e-4)  # MuJoCo keeps intrinsics in float32
    pos, R = pose_in_mount_frame(m, d, c)
    np.testing.assert_allclose(pos, [0.05, -0.01, 0.04], atol=1e-9)
    np.testing.assert_allclose(R, quat_to_mat(np.array(QUAT)), atol=1e-9)
    # the calibrated size is what the camera renders at, and the view it renders is the calibrated one
    assert scene.cameras[camera] == ImageSize(width=96, height=72) and plain.cameras[camera] == ImageSize(width=64,
                                                                                                         height=48)
    image = MeshRenderer(m, {camera: ImageSize(width=96, height=72)}).rgb(d, camera)
    pd = mujoco.MjData(plain.model)
    plain.reset(pd, np.random.default_rng(0))
    before = MeshRenderer(plain.model, {camera: ImageSize(width=96, height=72)}).rgb(pd, camera)
    assert image.shape == before.shape == (72, 96, 3) and np.abs(image.astype(int) - before).mean() > 5
    d.ctrl[scene.binding.arm_actuators] += 0.3  # it stays on its mount while the arm moves
    mujoco.mj_step(m, d, nstep=100)
    assert np.abs(d.xpos[m.cam_bodyid[c]] - pd.xpos[m.cam_bodyid[c]]).max() > 0.01
    pos, R = pose_in_mount_frame(m, d, c)
    np.testing.assert_allclose(pos, [0.05, -0.01, 0.04], atol=1e-9)
    np.testing.assert_allclose(R, quat_to_mat(np.array(QUAT)), atol=1e-9)


def test_robot_camera_fields_inline_and_their_errors(tmp_path):
    def build(cameras, robot="panda"):
        return Scene(scene_from_dict({"name": "x", "robot": {"name": "panda", "cameras": cameras}}, "lab.toml"),
                     robot=robot)

    scene = build({"wrist": {"size": [80, 60], "fovy": 40.0, "pos": [0.06, 0.0, 0.03]}})
    m = scene.model
    c = m.camera("robot/wrist").id
    assert scene.cameras["robot/wrist"] == ImageSize(width=80, height=60) and m.cam_fovy[c] == 40.0
    np.testing.assert_allclose(m.cam_pos[c], [0.06, 0.0, 0.03])
    (tmp_path / "w.toml").write_text("fovy = 52.0\n")  # the file wins over the scene's own fields
    scene = build({"wrist": {"fovy": 40.0, "calibration": str(tmp_path / "w.toml")}})
    assert scene.model.cam_fovy[scene.model.camera("robot/wrist").id] == 52.0
    # another robot in the scene's place: the scene robot's camera calibrations are not its own
    other = build({"wrist": {"fovy": 40.0}, "elbow": {"fovy": 40.0}}, robot="widowx")
    assert other.model.cam_fovy[other.model.camera("robot/cam").id] == 87.0
    (tmp_path / "bad.toml").write_text("fov = 3\n")
    for cameras, match in [
        ({"elbow": {"fovy": 40.0}}, r"lab\.toml: robot\.cameras\.elbow: panda carries no camera 'elbow' "
                                    r"\(views: wrist; cameras: wrist\)"),
        ({"wrist": {"calibration": str(tmp_path / "bad.toml")}}, r"bad\.toml: unknown fields \['fov'\]"),
        ({"wrist": {"focal": 3}}, r"robot\.cameras\.wrist\.focal: unknown field"),
        ({"wrist": {"size": [3, 3]}}, r"robot\.cameras\.wrist\.size: expected \[width, height\]"),
        ({"wrist": {"quat": [1, 0, 0, 0], "lookat": [0, 0, 1]}}, r"robot\.cameras\.wrist: give quat or lookat"),
        ({"robot/wrist": {"fovy": 40.0}}, r"robot\.cameras\.robot/wrist: name the camera .* without 'robot/'"),
        ([{"fovy": 40.0}], r"robot\.cameras: expected tables by name \(\[robot\.cameras\.<name>\]"),
    ]:
        with pytest.raises(SceneError, match=match):
            build(cameras)
    with pytest.raises(SceneError, match=r"robot\.cameras\.cam: camera 'cam' is already calibrated as "
                                         r"robot\.cameras\.wrist"):
        Scene(scene_from_dict({"name": "x", "robot": {"name": "widowx", "cameras": {
            "wrist": {"fovy": 40.0}, "cam": {"fovy": 50.0}}}}, "lab.toml"))
    with pytest.raises(SceneError, match=r"cameras\[0\]\.name: .*calibrated under \[robot\.cameras\.<name>\]"):
        scene_from_dict({"name": "x", "cameras": [{"name": "robot/wrist", "pos": [0, 0, 1]}]}, "lab.toml")


def write_lab(lab, robot_calibration: str = "cal/panda.toml") -> None:
    (lab / "cal").mkdir(parents=True)
    (lab / "cal" / "front.toml").write_text(FRONT)
    (lab / "cal" / "wrist.toml").write_text(WRIST)
    (lab / "cal" / "panda.toml").write_text('robot = "panda"\ndelay_s = 0.01\n[joints.joint1]\nkp = 4321.0\n')
    (lab / "cell.toml").write_text(
        f'name = "cell"\n[robot]\nname = "panda"\ncalibration = "{robot_calibration}"\n'
        '[robot.cameras.wrist]\ncalibration = "cal/wrist.toml"\n'
        '[[cameras]]\nname = "front"\nfovy = 50\npos = [1, 0, 1]\nlookat = [0, 0, 0.75]\n'
        'calibration = "cal/front.toml"\n')


def test_relative_calibration_paths_are_found_beside_the_scene_file(tmp_path, monkeypatch):
    lab, elsewhere = tmp_path / "lab", tmp_path / "elsewhere"
    write_lab(lab)
    elsewhere.mkdir()
    for cwd, path in [(elsewhere, lab / "cell.toml"), (REPO, lab / "cell.toml"), (lab, "cell.toml"),
                      (elsewhere, os.path.join("..", "lab", "cell.toml"))]:
        monkeypatch.chdir(cwd)
        spec = load_scene(path)
        monkeypatch.chdir(tmp_path)  # the folder was fixed when the file was read
        scene = Scene(spec)
        m = scene.model
        assert scene.calibration.source == str(lab / "cal" / "panda.toml")
        assert m.actuator_gainprm[m.actuator("robot/actuator1").id, 0] == 4321.0
        np.testing.assert_allclose(intrinsics_matrix(m, m.camera("front").id, 64, 48)[[0, 1, 0, 1], [0, 1, 2, 2]],
                                   [70.0, 69.0, 31.0, 25.0])
        assert scene.cameras == {"front": ImageSize(width=64, height=48), "robot/wrist": ImageSize(width=96, height=72)}
        np.testing.assert_allclose(m.cam_pos[m.camera("robot/wrist").id], [0.05, -0.01, 0.04])


def test_repository_paths_still_work_and_missing_files_say_where_they_were_looked_for(tmp_path, monkeypatch):
    lab = tmp_path / "lab"
    write_lab(lab, robot_calibration="calibration/panda/menagerie.toml")  # not beside the scene: the repository's
    monkeypatch.chdir(tmp_path)
    scene = Scene(load_scene(lab / "cell.toml"))
    assert scene.calibration.source == str(REPO / "calibration" / "panda" / "menagerie.toml")
    (lab / "cal" / "front.toml").unlink()
    with pytest.raises(SceneError, match=rf"^{lab / 'cell.toml'}: cameras\[0\]\.calibration: no file 'cal/front.toml' "
                                         rf"\(tried {lab / 'cal' / 'front.toml'}, {REPO / 'cal' / 'front.toml'}\)$"):
        Scene(load_scene(lab / "cell.toml"))
    # a scene built in Python looks in the working directory first
    monkeypatch.chdir(lab)
    scene = Scene(scene_from_dict({"name": "x", "robot": {"name": "panda", "calibration": "cal/panda.toml"}}))
    assert scene.calibration.source == str(lab / "cal" / "panda.toml")
