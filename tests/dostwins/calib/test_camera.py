"""Camera calibration against a "real" cell rendered by the twin: the printed board seen by cameras whose
intrinsics and poses are drawn away from the scene's nominal ones. Calibration must recover them (intrinsics
within 1%, pose within 5 mm / 0.5 degree), and a scene naming the written file must see the board where the
"real" picture has it."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.calib.board import DEFAULT_BOARD, parse_board
from dostwins.calib.board_scene import BoardScene, RenderedCell, nominal_cell, rendered_cell
from dostwins.calib.camera import calibrate_camera, detect_board
from dostwins.calib.handeye import read_robot_states
from dostwins.calib.transforms import from_pos_quat, invert, to_pos_quat
from dostwins.geometry import rotation_angle
from dostwins.calib.undistort import Undistorter, calibration_undistorter, scene_undistorters, undistort
from dostwins.cli import main
from dostwins.render.mesh import MeshRenderer
from dostwins.robots.registry import get_robot
from dostwins.scene.cameras import read_camera_calibration
from dostwins.scene.spec import RobotCameraSpec, SceneError, load_scene

BOARD = parse_board(DEFAULT_BOARD)
SCENE = REPO_ASSETS / "scenes" / "pick_cube.toml"


SIZE = ImageSize(height=360, width=480)


def nominal_spec(size: ImageSize = SIZE):
    return nominal_cell(load_scene(SCENE), size)


def intrinsics_error(got: list[float], want: list[float]) -> np.ndarray:
    """Relative errors of [fx, fy, cx, cy]."""
    return np.abs(np.asarray(got) / np.asarray(want) - 1)


def opencv_truth(cell: RenderedCell) -> tuple[np.ndarray, np.ndarray]:
    """The true camera in OpenCV's terms: K (principal point from the first pixel's centre) and the camera's pose
    with OpenCV's axes (x right, y down, looking along +z: MuJoCo's camera with y and z flipped)."""
    fx, fy, cx, cy = cell.intrinsics
    T = cell.pose.copy()
    T[:3, 1:3] *= -1
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]]), T


def pose_error(got: np.ndarray, want: np.ndarray) -> tuple[float, float]:
    D = invert(want) @ got
    return float(np.linalg.norm(D[:3, 3]) * 1000), float(np.degrees(rotation_angle(D[:3, :3])))


def corners_of(image: np.ndarray) -> dict[int, np.ndarray]:
    ids, px = detect_board(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), BOARD)
    return dict(zip(ids.tolist(), px, strict=True))


def corner_shift(a: np.ndarray, b: np.ndarray) -> float:
    """The mean distance (px) between the board corners the two images show."""
    ca, cb = corners_of(a), corners_of(b)
    common = sorted(set(ca) & set(cb))
    assert len(common) >= 12
    return float(np.mean([np.linalg.norm(ca[i] - cb[i]) for i in common]))


def one_error(stderr: str, message: str) -> bool:
    """stderr holds one error line (besides progress lines), and it says ``message``."""
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    return len(errors) == 1 and message in errors[0]


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    """A fixed camera and the board moved in front of it: 8 pictures."""
    return rendered_cell("fixed", load_scene(SCENE), tmp_path_factory.mktemp("fixed"), 8, 1, SIZE)


@pytest.fixture(scope="module")
def eye_to_hand(tmp_path_factory):
    """A fixed camera, the board in the gripper at 10 arm configurations, the states CSV beside the pictures."""
    return rendered_cell("eye-to-hand", load_scene(SCENE), tmp_path_factory.mktemp("eye_to_hand"), 10, 2, SIZE)


@pytest.fixture(scope="module")
def eye_in_hand(tmp_path_factory):
    """The Panda's wrist camera (offset from the model's), the board lying on the table, 10 configurations."""
    return rendered_cell("eye-in-hand", load_scene(SCENE), tmp_path_factory.mktemp("eye_in_hand"), 10, 3,
                         ImageSize(height=480, width=640))


# ------------------------------------------------------------------------------------------------ intrinsics
def test_the_twin_camera_is_opencvs_pinhole(fixed):
    """The corners found in a render lie where OpenCV's pinhole model with the scene camera's intrinsics puts them
    (principal point: dostwins' cx - 0.5; y down; the camera looking along +z): the convention every calibration
    file's intrinsics rest on."""
    K, T_world_cam = opencv_truth(fixed)
    errors = []
    for path, T_world_board in zip(fixed.pictures.paths, fixed.pictures.T_world_board, strict=True):
        ids, px = detect_board(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), BOARD)
        T = invert(T_world_cam) @ T_world_board
        p = BOARD.corners[ids] @ T[:3, :3].T + T[:3, 3]
        uv = p @ K.T
        errors.append(px - uv[:, :2] / uv[:, 2:])
    e = np.concatenate(errors)
    assert np.abs(e.mean(axis=0)).max() < 0.03  # no offset (a half-pixel one would show here)
    assert np.sqrt((e ** 2).sum(axis=1).mean()) < 0.2


def test_intrinsics_from_rendered_board(fixed, tmp_path):
    pictures = fixed.pictures
    out = tmp_path / "cell" / "front.toml"
    result = calibrate_camera(pictures.paths, BOARD, progress=False)
    assert intrinsics_error(result.intrinsics.values, fixed.intrinsics).max() < 0.01
    assert result.intrinsics.rms_px < 0.3 and len(result.used) == 8 and not result.skipped
    assert all(0 < d.error_px < 0.5 for d in result.used)
    result.write(out)
    data = read_camera_calibration(out, "front")  # the scenes' own reader: the fields it knows, checked
    assert data["size"] == [480, 360] and len(data["intrinsics"]) == 4 and len(data["distortion"]) == 5
    assert "pos" not in data and "quat" not in data  # no robot states: the scene keeps the camera's pose
    text = out.read_text()
    assert all(f"{p.name}: " in text for p in pictures.paths)  # every picture's error, as comments
    report = json.loads((tmp_path / "cell" / "front.fit.json").read_text())
    assert [Path(i["file"]).name for i in report["images"]] == [p.name for p in pictures.paths]
    assert report["not_used"] == []


def test_pictures_without_the_board_are_listed_not_fatal(fixed, tmp_path, capsys):
    folder, pictures = fixed.pictures.paths[0].parent, fixed.pictures
    blank = np.array(Image.open(pictures.paths[0]))
    blank[:] = blank.mean(axis=(0, 1)).astype(np.uint8)  # the camera's picture with nothing in it
    Image.fromarray(blank).save(tmp_path / "empty.png")
    half = np.array(Image.open(pictures.paths[1]))
    half[:, : half.shape[1] * 4 // 5] = 128  # only a sliver of the board left
    Image.fromarray(half).save(tmp_path / "cut.png")
    out = tmp_path / "front.toml"
    args = ["calibrate", "camera", str(folder), str(tmp_path / "empty.png"), str(tmp_path / "cut.png"), "--out",
            str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "not used: empty.png: no board found" in text and "over 8 of 10 pictures" in text
    assert "cut.png" in text
    report = json.loads((tmp_path / "front.fit.json").read_text())
    assert {Path(s["file"]).name for s in report["not_used"]} == {"empty.png", "cut.png"}
    assert "empty.png: not used: no board found" in out.read_text()
    # too few pictures with the board is an error that says so
    assert main(["calibrate", "camera", *map(str, pictures.paths[:3]), str(tmp_path / "empty.png"), "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert "found in 3 of 4 pictures, at least 4 are needed" in err and "empty.png" in err


def lens_warp(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """A pinhole picture as a lens with OpenCV distortion ``dist`` would have taken it."""
    h, w = image.shape[:2]
    # the lens image at pixel p shows the pinhole image at undistort(p)
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)), -1).reshape(-1, 1, 2)
    src = cv2.undistortPoints(grid, K, dist, P=K).reshape(h, w, 2)
    return cv2.remap(image, src[..., 0], src[..., 1], cv2.INTER_LINEAR)


def test_a_picture_far_worse_than_the_others_is_left_out(fixed, tmp_path):
    K, _ = opencv_truth(fixed)
    odd = tmp_path / "odd.png"
    Image.fromarray(lens_warp(np.array(Image.open(fixed.pictures.paths[3])), K, np.array([-0.4, 0, 0, 0, 0.]))
                    ).save(odd)  # as if another camera had taken it
    result = calibrate_camera([*fixed.pictures.paths, odd], BOARD, progress=False)
    assert [s.path.name for s in result.skipped] == ["odd.png"]
    assert result.skipped[0].reason.startswith("reprojection error ") and "a bad detection" in result.skipped[0].reason
    assert len(result.used) == 8 and intrinsics_error(result.intrinsics.values, fixed.intrinsics).max() < 0.01


def test_distortion_is_recovered_and_undone(fixed, tmp_path):
    """Pictures through a lens (the pinhole renders warped with known coefficients): the fit finds the lens, and
    undistort() turns a recorded frame back into what the twin's pinhole renders."""
    pictures = fixed.pictures
    K, _ = opencv_truth(fixed)
    dist = np.array([-0.15, 0.05, 0.0, 0.0, 0.0])
    h, w = SIZE.height, SIZE.width
    lens = []
    for i, p in enumerate(pictures.paths):
        Image.fromarray(lens_warp(np.array(Image.open(p)), K, dist)).save(tmp_path / f"lens_{i}.png")
        lens.append(tmp_path / f"lens_{i}.png")
    result = calibrate_camera(lens, BOARD, terms=2, progress=False)
    assert intrinsics_error(result.intrinsics.values, fixed.intrinsics).max() < 0.01
    assert result.distortion[0] == pytest.approx(-0.15, abs=0.02)
    out = tmp_path / "lens.toml"
    result.write(out)
    pinhole = np.array(Image.open(pictures.paths[0]))
    recorded = np.array(Image.open(lens[0]))
    fixed_frame = undistort(recorded, out)
    assert fixed_frame.shape == recorded.shape and fixed_frame.dtype == np.uint8
    assert corner_shift(fixed_frame, pinhole) < 0.3 < corner_shift(recorded, pinhole)
    assert undistort(pinhole, {"size": [w, h], "intrinsics": [1, 1, 0, 0]}) is pinhole  # no distortion: as is
    with pytest.raises(ValueError, match="calibrated at 480x360"):
        calibration_undistorter(out)(pinhole[:100])


# ------------------------------------------------------------------------------------------------ hand-eye
def test_eye_to_hand_recovers_the_camera_in_the_world(eye_to_hand, tmp_path, capsys):
    pictures = eye_to_hand.pictures
    out = tmp_path / "cell" / "front.toml"
    assert main(["calibrate", "camera", *map(str, pictures.paths), "--robot-states", str(eye_to_hand.states),
                 "--scene", str(SCENE), "--camera", "front", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "eye-to-hand" in text and "in the world frame of scene" in text
    data = read_camera_calibration(out, "front")
    assert intrinsics_error(data["intrinsics"], eye_to_hand.intrinsics).max() < 0.01
    mm, deg = pose_error(from_pos_quat(data["pos"], data["quat"]), eye_to_hand.pose)
    assert mm < 5 and deg < 0.5, (mm, deg)
    report = json.loads((tmp_path / "cell" / "front.fit.json").read_text())
    assert report["hand_eye"]["rms_px"] < 0.5 and len(report["hand_eye"]["images"]) == 10
    # the board in the tool frame comes out too: 6 cm beyond the tool centre point
    np.testing.assert_allclose(report["hand_eye"]["board_pose"]["pos"], [0, 0, 0.06], atol=0.003)

    # a scene naming the file sees the board where the real picture has it; the nominal scene does not
    spec = nominal_spec()
    calibrated = replace(spec, cameras=[replace(spec.cameras[0], calibration=str(out))])
    shifts = {}
    for name, s in (("calibrated", calibrated), ("nominal", spec)):
        twin = BoardScene(s, BOARD, carried=True, px_per_square=96)
        d = mujoco.MjData(twin.model)
        twin.reset(d, np.random.default_rng(0))
        twin.binding.set_home(d, pictures.joints[4])
        mujoco.mj_forward(twin.model, d)
        image = MeshRenderer(twin.model, twin.cameras).rgb(d, "front")
        assert image.shape == (360, 480, 3)
        shifts[name] = corner_shift(image, np.array(Image.open(pictures.paths[4])))
    assert shifts["calibrated"] < 0.5 and shifts["nominal"] > 2, shifts


def test_eye_to_hand_without_a_scene_is_in_the_base_frame(eye_to_hand, tmp_path):
    folder = eye_to_hand.states.parent
    out = tmp_path / "front.toml"
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(eye_to_hand.states), "--robot", "panda",
                 "--out", str(out)]) == 0
    data = read_camera_calibration(out, "front")
    real = BoardScene(nominal_spec(), BOARD)
    T_base = from_pos_quat(real.base_pos, real.base_quat)
    mm, deg = pose_error(T_base @ from_pos_quat(data["pos"], data["quat"]), eye_to_hand.pose)
    assert mm < 5 and deg < 0.5
    assert "panda's base frame" in out.read_text()


def test_eye_in_hand_recovers_the_wrist_camera_on_its_mount(eye_in_hand, tmp_path, capsys):
    pictures, T_board = eye_in_hand.pictures, eye_in_hand.T_world_board
    folder = eye_in_hand.states.parent
    out = tmp_path / "wrist.toml"
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(eye_in_hand.states), "--robot", "panda",
                 "--camera", "wrist", "--out", str(out)]) == 0
    assert "eye-in-hand" in capsys.readouterr().out
    data = read_camera_calibration(out, "wrist")
    assert intrinsics_error(data["intrinsics"], eye_in_hand.intrinsics).max() < 0.01
    mm, deg = pose_error(from_pos_quat(data["pos"], data["quat"]), eye_in_hand.pose)
    assert mm < 5 and deg < 0.5, (mm, deg)
    report = json.loads((tmp_path / "wrist.fit.json").read_text())
    board_pos = np.array(report["hand_eye"]["board_pose"]["pos"])  # the board in the robot's base frame
    real = BoardScene(nominal_spec(), BOARD)
    want_board = invert(from_pos_quat(real.base_pos, real.base_quat)) @ T_board
    assert np.linalg.norm(board_pos - want_board[:3, 3]) < 0.005

    # the scene names it for its robot's camera, and its wrist view then sees the board as the real one did
    spec = nominal_spec()
    spec = replace(spec, robot=replace(spec.robot, cameras={"wrist": RobotCameraSpec(calibration=str(out))}))
    twin = BoardScene(spec, BOARD, px_per_square=96)
    assert twin.cameras["robot/wrist"] == ImageSize(height=480, width=640)
    d = mujoco.MjData(twin.model)
    twin.reset(d, np.random.default_rng(0))
    twin.place_board(d, T_board)
    twin.binding.set_home(d, pictures.joints[2])
    mujoco.mj_forward(twin.model, d)
    image = MeshRenderer(twin.model, twin.cameras).rgb(d, "robot/wrist")
    assert corner_shift(image, np.array(Image.open(pictures.paths[2]))) < 0.5
    assert scene_undistorters(twin).keys() == {"robot/wrist"}  # its distortion is there for replays to undo
    assert isinstance(scene_undistorters(twin)["robot/wrist"], Undistorter)


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_pictures_are_one_line_errors(fixed, tmp_path, capsys):
    pictures = fixed.pictures
    out = tmp_path / "x.toml"
    (tmp_path / "notes.png").write_text("not a picture")
    small = tmp_path / "small.png"
    Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(small)
    cases = [([str(tmp_path / "notes.png")], "notes.png: cannot read it as an image"),
             ([*map(str, pictures.paths[:2]), str(small)], "small.png: 320x240, but"),
             ([str(tmp_path / "missing.png")], "missing.png: no such image"),
             ([str(tmp_path / "none")], "none: no such image"),
             ([*map(str, pictures.paths), "--board", "charuco:7x5,square=0.04,marker=0.03,dict=5X5_50"],
              "found in 0 of 8 pictures"),
             ([*map(str, pictures.paths[:2])], "found in all 2 pictures given, at least 4 are needed: take more")]
    (tmp_path / "none").mkdir()
    cases[3] = ([str(tmp_path / "none")], "none: no pictures in the folder")
    for args, message in cases:
        assert main(["calibrate", "camera", *args, "--out", str(out)]) == 2, message
        err = capsys.readouterr().err
        assert one_error(err, message), err
    assert not out.exists()


def test_bad_robot_states_are_one_line_errors(eye_to_hand, tmp_path, capsys):
    pictures, folder = eye_to_hand.pictures, eye_to_hand.states.parent
    good = eye_to_hand.states.read_text().splitlines()
    header, rows = good[0], good[1:]
    joints = header.split(",")[1:]
    cases = {
        "missing_row": ([header, *rows[:-1]], f"no row for image {pictures.paths[-1].name!r}"),
        "bad_number": ([header, rows[0], rows[1].replace(rows[1].split(",")[3], "abc", 1), *rows[2:]],
                       f"row 3, column {joints[2]!r}: not a number: 'abc'"),
        "unknown_column": ([header.replace("joint4", "j4"), *rows], "column 'j4' is not a joint of panda (joints"),
        "missing_column": ([",".join(header.split(",")[:-1]), *(",".join(r.split(",")[:-1]) for r in rows)],
                           "no column for joint 'joint7' of panda"),
        "not_joints": (["image,a,b", *(",".join(r.split(",")[:3]) for r in rows)], "are neither panda's joints"),
        "first_column": ([header.replace("image", "file"), *rows], "row 1: the first column must be 'image'"),
        "twice": ([header, *rows, rows[0]], f"row {len(rows) + 2}: image {pictures.paths[0].name!r} is already on "
                                            f"row 2"),
        "short_row": ([header, rows[0], ",".join(rows[1].split(",")[:5]), *rows[2:]], "row 3: 5 values"),
        "nan": ([header, rows[0].replace(rows[0].split(",")[1], "nan", 1), *rows[1:]], "row 2, column 'joint1'"),
        "empty": ([], "empty"),
        "same_pose": ([header, *(r.split(",")[0] + "," + ",".join(rows[0].split(",")[1:]) for r in rows)],
                      "turn the tool by at most 0.0 degrees"),
    }
    for name, (lines, message) in cases.items():
        path = tmp_path / f"{name}.csv"
        path.write_text("\n".join(lines) + "\n")
        code = main(["calibrate", "camera", str(folder), "--robot-states", str(path), "--robot", "panda", "--out",
                     str(tmp_path / "x.toml")])
        err = capsys.readouterr().err
        assert code == 2 and one_error(err, message), (name, err)
        if name != "same_pose":
            assert str(path) in err, (name, err)
    # the tool poses themselves, in place of joint positions, give the same camera
    states = read_robot_states(eye_to_hand.states, get_robot("panda"))
    lines = ["image,x,y,z,qw,qx,qy,qz"]
    for p in pictures.paths:
        pos, quat = to_pos_quat(states.pose_of(p))
        lines.append(",".join([p.name, *map(repr, pos.tolist()), *map(repr, quat.tolist())]))
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(tmp_path / "poses.csv"), "--scene",
                 str(SCENE), "--out", str(tmp_path / "p.toml")]) == 0
    capsys.readouterr()
    data = read_camera_calibration(tmp_path / "p.toml", "front")
    mm, deg = pose_error(from_pos_quat(data["pos"], data["quat"]), eye_to_hand.pose)
    assert mm < 5 and deg < 0.5
    # the wrong set-up (the fixed camera's pictures called the wrist camera's) is caught, not written
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(folder / "states.csv"), "--robot", "panda",
                 "--camera", "wrist", "--out", str(tmp_path / "w.toml")]) == 2
    assert "is the camera not eye-to-hand" in capsys.readouterr().err
    assert main(["calibrate", "camera", str(folder), "--robot", "panda", "--out", str(tmp_path / "w.toml")]) == 2
    assert "give --robot-states too" in capsys.readouterr().err
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(folder / "states.csv"), "--out",
                 str(tmp_path / "w.toml")]) == 2
    assert "needs --robot or --scene" in capsys.readouterr().err
    # a camera the scene does not have (a typo) is refused, not calibrated as some fixed camera
    assert main(["calibrate", "camera", str(folder), "--robot-states", str(folder / "states.csv"), "--scene",
                 str(SCENE), "--camera", "frnot", "--out", str(tmp_path / "w.toml")]) == 2
    assert "--camera frnot: not a camera of scene" in capsys.readouterr().err


def test_the_distortion_field_is_checked(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("size = [64, 48]\nintrinsics = [50, 50, 32, 24]\ndistortion = [0.1, 0.2, 0.3]\n")
    spec = nominal_spec(ImageSize(height=48, width=64))
    spec = replace(spec, cameras=[replace(spec.cameras[0], calibration=str(path))])
    with pytest.raises(SceneError, match=r"distortion: expected 4 or 5 or 8 or 12 or 14 numbers"):
        BoardScene(spec, BOARD)


# ------------------------------------------------------------------------------------------------ full recovery
@pytest.mark.slow
@pytest.mark.parametrize("setup, robot", [("fixed", "panda"), ("eye-to-hand", "panda"), ("eye-in-hand", "panda"),
                                          ("eye-to-hand", "ur5e"), ("eye-in-hand", "ur5e")])
def test_full_recovery(setup, robot, tmp_path, capsys):
    """20 pictures at 640x480 with the default 5 distortion terms, as a lab would take them: intrinsics within
    1%, pose within 5 mm / 0.5 degree (the issue's figures), for the Panda and the UR5e (the camera on its
    Robotiq gripper)."""
    size = ImageSize(height=480, width=640)
    cell = rendered_cell(setup, load_scene(SCENE), tmp_path / "pictures", 20, 10, size, robot=robot)
    out = tmp_path / "cam.toml"
    args = ["calibrate", "camera", str(tmp_path / "pictures"), "--out", str(out)]
    if cell.states is not None:
        args += ["--robot-states", str(cell.states), "--robot", robot, "--camera", cell.camera]
    assert main(args) == 0, capsys.readouterr().err
    base = BoardScene(cell.nominal, BOARD)
    T_base = from_pos_quat(base.base_pos, base.base_quat) if setup == "eye-to-hand" else None
    errors = cell.errors(read_camera_calibration(out, cell.camera), T_base)
    assert errors["intrinsics_rel"] < 0.01, errors
    if setup != "fixed":
        assert errors["pos_mm"] < 5 and errors["rot_deg"] < 0.5, errors


def test_a_wrist_camera_is_placed_on_the_arm_the_states_give():
    from dostwins.calib.mounts import camera_mount

    aloha = get_robot("aloha")
    right = camera_mount(aloha, "right_wrist", arm=1)
    assert right.mode == "eye-in-hand" and "vx300s_right/gripper_link" in right.frame
    with pytest.raises(ValueError, match="moves relative to the tool centre point of aloha's left arm"):
        camera_mount(aloha, "right_wrist", arm=0)
    assert camera_mount(aloha, "front").mode == "eye-to-hand"  # not a camera the robot carries
