"""`dostwins twin new` from real parts (a synthetic scan of the cell, the shipped bunny, camera, controller and
appearance calibration files), then `dostwins twin check` on it; bad inputs; --force."""

from __future__ import annotations

import base64
import contextlib
import io
import re
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest
from PIL import Image

from dostwins.cli import main
from dostwins.geometry import axis_angle_quat, look_at_quat, quat_to_mat
from dostwins.render.binding import SplatBinding, quat_mul
from dostwins.render.splats import Splats, write_ply
from dostwins.render.meshsplat import sample_surfaces, splats_from_samples
from dostwins.robots.calibration import Calibration
from dostwins.scene.appearance import Appearance
from dostwins.scene.build import Scene
from dostwins.scene.spec import load_scene

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def run(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def scan_of(scene: Scene, path: Path, noise: bool = False) -> Path:
    """A 'scan' of the cell: area-uniform gaussians on the sim's visual surfaces but the floor at the nominal pose
    (robot home), in a scan frame (scaled 0.6, rotated, moved) with 1 mm noise; or, with ``noise``, as many
    gaussians scattered at random."""
    samples = sample_surfaces(scene.model, 0.012, max_samples=10_000)
    samples = samples.subset(scene.model.geom_type[samples.geom] != mujoco.mjtGeom.mjGEOM_PLANE)
    data = scene.nominal_data()
    world = SplatBinding.from_groups(scene.model, splats_from_samples(samples)).posed(data.xpos, data.xquat)
    rng = np.random.default_rng(0)
    s, R, t = 0.6, quat_to_mat(axis_angle_quat(AXIS, 2.0)), np.array([0.4, -1.2, 0.7])
    means = world.means @ R.T * s + t + rng.normal(0, 0.001 * s, world.means.shape)
    if noise:
        means = rng.uniform(-1, 1, means.shape)
    scan = Splats(means.astype(np.float32), quat_mul(axis_angle_quat(AXIS, 2.0), world.quats), world.scales * s,
                  world.opacities, world.sh)
    return write_ply(scan, path)


@pytest.fixture(scope="module")
def parts(tmp_path_factory) -> dict[str, Path]:
    """A cell's parts as a lab has them: the scene's parts without a scan first (what the scan and calibrations are
    taken against), a scan of it, a fixed camera's and the wrist camera's calibration files, a controller
    calibration and an appearance file."""
    tmp = tmp_path_factory.mktemp("cell")
    rc, out, err = run("twin", "new", "base", "--robot", "panda", "--objects", "bunny", "--out", str(tmp / "base"))
    assert rc == 0, err
    base = Scene(load_scene(tmp / "base" / "base.toml"))
    cal = tmp / "calibration"
    cal.mkdir()
    pos = [0.85, 0.05, 1.3]
    quat = look_at_quat(pos, [0.0, 0.0, 0.75], [0, 0, 1])
    (cal / "front.toml").write_text(
        "# calibrated by dostwins calibrate camera\nsize = [96, 72]\nintrinsics = [80.0, 80.5, 48.2, 36.1]\n"
        f"distortion = [-0.1, 0.05, 0.0, 0.0, 0.0]\npos = {pos}\nquat = {[float(q) for q in quat]}\n")
    (cal / "wrist.toml").write_text("size = [64, 64]\nintrinsics = [50.0, 50.0, 32.0, 32.0]\n"
                                    "pos = [0.07, 0.0, 0.03]\nlookat = [0.0, 0.0, 0.14]\nup = [1.0, 0.0, 0.0]\n")
    (cal / "panda.toml").write_text(Calibration.read(base.model, base.robot).to_toml())
    Appearance().write(cal / "appearance.toml")
    return {"tmp": tmp, "scan": scan_of(base, tmp / "cell_scan.ply"), "front": cal / "front.toml",
            "wrist": cal / "wrist.toml", "controller": cal / "panda.toml", "appearance": cal / "appearance.toml"}


@pytest.fixture(scope="module")
def full(parts) -> tuple[Path, str, str]:
    tmp = parts["tmp"]
    rc, out, err = run("twin", "new", "my_cell", "--robot", "panda", "--scan", str(parts["scan"]), "--scale", "1.6",
                       "--objects", "bunny", "--cameras", str(parts["front"]), str(parts["wrist"]),
                       "--calibration", str(parts["controller"]), "--appearance", str(parts["appearance"]),
                       "--out", str(tmp / "scenes"))
    assert rc == 0, err
    return tmp / "scenes" / "my_cell.toml", out, err


def test_new_writes_a_scene_that_loads_and_builds_from_every_part(full, parts):
    path, out, err = full
    spec = load_scene(path)
    scene = Scene(spec)
    assert spec.robot.name == "panda" and Path(spec.robot.calibration) == parts["controller"]
    assert Path(spec.appearance) == parts["appearance"] and scene.appearance is not None
    assert [o.asset for o in spec.objects] == ["bunny"] and spec.objects[0].pos == [0.0, 0.0]
    (front,) = spec.cameras
    assert front.name == "front" and Path(front.calibration) == parts["front"] and front.mode == "splat"
    assert Path(spec.robot.cameras["wrist"].calibration) == parts["wrist"]
    assert scene.cameras["front"].width == 96 and scene.cameras["robot/wrist"].width == 64
    # the scan, registered and split by body: the world, the bunny and the robot's links, each in its body frame
    bodies = {sp.body for sp in spec.splats}
    assert {"world", "bunny"} <= bodies and sum(b.startswith("robot/") for b in bodies) >= 6
    assert all(Path(sp.path).parent == path.parent / "my_cell_splats" for sp in spec.splats)
    scale = float(re.search(r"^registered .*: scale ([0-9.]+),", out, flags=re.M).group(1))
    assert abs(scale - 1 / 0.6) < 0.01 and f"wrote {path}" in out  # the scan was scaled by 0.6
    assert "splat import" not in out and "registering" in err  # the stages go to stderr as they start
    # the file says where each part came from
    text = path.read_text()
    assert "dostwins twin new my_cell --robot panda" in text or "# my_cell" in text
    for needle in ("controller calibration (dostwins calibrate controller)", "camera calibration (dostwins calibrate "
                   "camera)", "appearance calibration", "imported object assets/objects/bunny", "registered to the "
                   "robot (dostwins splat import)", "default layout"):
        assert needle in text, needle


def test_check_renders_every_camera_and_lists_nothing_missing(full, tmp_path):
    path = full[0]
    rc, out, err = run("twin", "check", str(path), "--out", str(tmp_path))
    assert rc == 0, err
    assert "warnings" not in out, out  # every part is there
    for cam, size in (("front", (72, 96)), ("robot_wrist", (64, 64))):
        img = np.asarray(Image.open(tmp_path / "cameras" / f"{cam}.png"))
        assert img.shape[:2] == size and img.std() > 10
    assert re.search(r"camera front: 96x72 splat .* \(robot on [1-9]", out), out
    assert "joint2" in out and "touches table" in out and re.search(r"reach: \d+/25 points", out)
    page = (tmp_path / "summary.html").read_text()
    pngs = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    assert len(pngs) == 2 and all(base64.b64decode(p)[:4] == b"\x89PNG" for p in pngs)
    assert "usable" in page and "http" not in page.replace("http-equiv", "")


def test_check_of_a_bare_twin_lists_exactly_what_is_missing(tmp_path):
    rc, _, err = run("twin", "new", "bare", "--robot", "panda", "--out", str(tmp_path))
    assert rc == 0, err
    rc, out, err = run("twin", "check", str(tmp_path / "bare.toml"), "--out", str(tmp_path / "check"))
    assert rc == 0, err
    found = re.findall(r"^  - (.*)$", out, flags=re.M)
    fixes = re.findall(r"^      fix: (.*)$", out, flags=re.M)
    assert [f.split(":")[0] for f in found] == [
        "no controller calibration", "camera front is uncalibrated", "camera wrist (robot/wrist, carried by panda) "
        "is uncalibrated", "no scan splats and no background photo", "no appearance calibration"], found
    assert len(fixes) == 5 and "dostwins calibrate controller" in fixes[0] and "--camera front" in fixes[1]
    assert "--camera wrist" in fixes[2] and "--scan SCAN.ply" in fixes[3] and "calibrate appearance" in fixes[4]
    page = (tmp_path / "check" / "summary.html").read_text()
    assert page.count("<li>") == 5 and "fix: <code>dostwins excite" in page


def test_check_says_which_objects_have_no_collision_and_which_cameras_have_no_pose(tmp_path, parts):
    (tmp_path / "wrist_k.toml").write_text("size = [64, 64]\nintrinsics = [50.0, 50.0, 32.0, 32.0]\n")
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--cameras", f"wrist={tmp_path / 'wrist_k.toml'}",
                     "--out", str(tmp_path))
    assert rc == 0, err
    text = (tmp_path / "c.toml").read_text() + ('\n[[objects]]\nname = "ghost"\nfixed = true\npos = [0.2, 0.2]\n'
                                                '[[objects.geoms]]\nshape = "box"\nsize = [0.02, 0.02, 0.02]\n'
                                                'collide = false\n')
    (tmp_path / "c.toml").write_text(text)
    rc, out, err = run("twin", "check", str(tmp_path / "c.toml"), "--out", str(tmp_path / "check"))
    assert rc == 0, err
    assert "camera wrist: " in out and "has intrinsics only" in out
    assert "object ghost has no collision geometry" in out and "dostwins asset import MESH --name ghost" in out


def test_check_refuses_a_robot_inside_an_object_and_a_scene_that_does_not_build(tmp_path):
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--out", str(tmp_path))
    assert rc == 0, err
    base = (tmp_path / "c.toml").read_text()
    (tmp_path / "post.toml").write_text(base + '\n[[objects]]\nname = "post"\nshape = "box"\nsize = [0.05, 0.05, 0.4]'
                                               '\nfixed = true\npos = [-0.5, 0.0]\n')
    rc, out, err = run("twin", "check", str(tmp_path / "post.toml"), "--out", str(tmp_path / "p"))
    assert rc == 2 and "unusable" in err and "touches post" in err, err
    assert "unusable" in (tmp_path / "p" / "summary.html").read_text()
    (tmp_path / "broken.toml").write_text(base + '\n[[objects]]\nname = "x"\nasset = "no_such_asset"\n')
    rc, out, err = run("twin", "check", str(tmp_path / "broken.toml"), "--out", str(tmp_path / "b"))
    assert rc == 2 and "does not build" in err and "no_such_asset" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run("twin", "check", "no_such_twin")
    assert rc == 2 and err.startswith("error: ") and "no such scene" in err


@pytest.mark.parametrize("args, message", [
    (["--robot", "nonesuch"], "no robot 'nonesuch'"),
    (["--robot", "panda", "--objects", "no_such_asset"], "no imported object 'no_such_asset'"),
    (["--robot", "panda", "--objects", "bunny@1,x"], "expected [NAME=]ASSET[@X,Y[,YAW]]"),
    (["--robot", "panda", "--calibration", "missing.toml"], "--calibration missing.toml: no such file"),
    (["--robot", "panda", "--cameras", "missing.toml"], "--cameras missing.toml: no such file"),
    (["--robot", "panda", "--scan", "missing.ply"], "--scan missing.ply: no such file"),
    (["--robot", "panda", "--appearance", "missing.toml"], "--appearance missing.toml: no such file"),
])
def test_bad_inputs_are_one_line_errors(tmp_path, args, message):
    rc, out, err = run("twin", "new", "c", *args, "--out", str(tmp_path))
    assert rc == 2 and err.startswith("error: ") and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "c.toml").exists()


def test_bad_calibration_files_are_one_line_errors(tmp_path, parts):
    other = tmp_path / "ur5e.toml"
    other.write_text(parts["controller"].read_text().replace('robot = "panda"', 'robot = "ur5e"'))
    no_pose = tmp_path / "side.toml"
    no_pose.write_text("size = [64, 64]\nintrinsics = [50.0, 50.0, 32.0, 32.0]\n")
    for args, message in ((["--calibration", str(other)], "ur5e"), (["--cameras", str(no_pose)], "has no pose")):
        rc, _, err = run("twin", "new", "c", "--robot", "panda", *args, "--out", str(tmp_path))
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_a_scan_that_does_not_register_leaves_nothing(tmp_path, parts):
    base = Scene(load_scene(parts["tmp"] / "base" / "base.toml"))
    noise = scan_of(base, tmp_path / "noise.ply", noise=True)
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--objects", "bunny", "--scan", str(noise),
                     "--scale", "1.6", "--out", str(tmp_path / "s"))
    errors = [line for line in err.splitlines() if not line.startswith("twin new: [")]  # the stages as they start
    assert rc == 2 and len(errors) == 1 and "does not register to panda" in errors[0], err
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())
    # one that registers, held to a coverage it does not reach (the scan's own share of the robot is ~70%)
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--objects", "bunny", "--scan", str(parts["scan"]),
                     "--scale", "1.6", "--min-coverage", "0.99", "--out", str(tmp_path / "s"))
    assert rc == 2 and "of the robot's surface matched (needs 99%)" in err, err
    assert not any((tmp_path / "s").iterdir())


def test_force_is_needed_to_replace_a_twin(tmp_path):
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--out", str(tmp_path))
    assert rc == 0, err
    first = (tmp_path / "c.toml").read_text()
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--objects", "bunny", "--out", str(tmp_path))
    assert rc == 2 and "exists; pass --force" in err and (tmp_path / "c.toml").read_text() == first
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--objects", "bunny", "--out", str(tmp_path), "--force")
    assert rc == 0, err
    assert tomllib.loads((tmp_path / "c.toml").read_text())["objects"][0]["asset"] == "bunny"


def test_a_cameras_toml_names_the_calibration_files(tmp_path, parts):
    listing = tmp_path / "cameras.toml"
    listing.write_text(f'[side]\ncalibration = "{parts["front"]}"\nmode = "hybrid"\n'
                       f'[wrist]\ncalibration = "{parts["wrist"]}"\n')
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--cameras", str(listing), "--out", str(tmp_path))
    assert rc == 0, err
    spec = load_scene(tmp_path / "c.toml")
    assert [(c.name, c.mode, Path(c.calibration)) for c in spec.cameras] == [("side", "hybrid", parts["front"])]
    assert Path(spec.robot.cameras["wrist"].calibration) == parts["wrist"]
    listing.write_text('[side]\nmode = "splat"\n')
    rc, _, err = run("twin", "new", "c", "--robot", "panda", "--cameras", str(listing), "--out", str(tmp_path),
                     "--force")
    assert rc == 2 and "[side]: needs calibration" in err, err
