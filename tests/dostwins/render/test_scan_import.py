"""From a scanned .ply to a twin that renders it: `dostwins splat import`, then the scene's cameras in
splat and hybrid mode through the normal camera interface, with the scanned robot following the sim."""

from __future__ import annotations

import contextlib
import io

import math
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.cli import main
from dostwins.geometry import axis_angle_quat, quat_to_mat
from dostwins.render.binding import SplatBinding, quat_mul
from dostwins.render.splats import Splats, read_ply, write_ply
from dostwins.render.meshsplat import sample_surfaces, splats_from_samples
from dostwins.render.raster import SplatRasterizer
from dostwins.render.twin import TwinRenderer, camera_views
from dostwins.scene.build import Scene
from dostwins.scene.spec import load_scene

SCENE = REPO_ASSETS / "scenes" / "pick_cube.toml"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)) / 255.0 ** 2
    return math.inf if mse == 0 else 10 * math.log10(1 / mse)


@pytest.fixture(scope="module")
def scanned(tmp_path_factory) -> tuple[Path, Path, Scene, Splats]:
    """A 'scan' of the pick_cube cell: area-uniform flat gaussians on the sim's visual surfaces (not the floor)
    at the nominal pose, in a scan frame (scaled, rotated, moved) with 1 mm
    noise; and its import."""
    tmp = tmp_path_factory.mktemp("scan")
    scene = Scene(load_scene(SCENE))
    samples = sample_surfaces(scene.model, 0.006, max_samples=40_000)
    samples = samples.subset(scene.model.geom_type[samples.geom] != mujoco.mjtGeom.mjGEOM_PLANE)
    groups = splats_from_samples(samples)
    data = scene.nominal_data()
    world = SplatBinding.from_groups(scene.model, groups).posed(data.xpos, data.xquat)
    rng = np.random.default_rng(0)
    s, R = 0.6, quat_to_mat(axis_angle_quat(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 2.0))
    t = np.array([0.4, -1.2, 0.7])
    scan = Splats((world.means @ R.T * s + t + rng.normal(0, 0.001 * s, world.means.shape)).astype(np.float32),
                  quat_mul(axis_angle_quat(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 2.0),
                            world.quats), world.scales * s, world.opacities, world.sh)
    scan_path = write_ply(scan, tmp / "cell_scan.ply")
    out = tmp / "cell"
    said = io.StringIO()
    with contextlib.redirect_stderr(said):
        assert main(["splat", "import", str(scan_path), "--scene", str(SCENE), "--out", str(out),
                     "--scale", "1.6"]) == 0
    (tmp / "import.log").write_text(said.getvalue())
    return out, tmp, scene, world


def test_the_import_says_each_stage_as_it_starts(scanned):
    """Registration of a large scan takes tens of seconds: the command is not silent meanwhile."""
    lines = (scanned[1] / "import.log").read_text().splitlines()
    stages = [line.split("] ", 1)[1].split()[0] for line in lines if line.startswith("splat import: [")]
    assert stages == ["reading", "sampling", "registering", "registered", "writing"], lines


def test_import_recovers_the_scan_frame_and_splits_by_body(scanned):
    out, _, scene, world = scanned
    entries = tomllib.loads((out / "splats.toml").read_text())["splats"]
    bodies = {e["body"] for e in entries}
    assert {"world", "cube"} <= bodies and sum(b.startswith("robot/") for b in bodies) >= 6
    groups = {e["body"]: read_ply(e["path"]) for e in entries}
    assert sum(len(g) for g in groups.values()) == len(world)
    # the cube's group, in the cube's frame, lies on the cube (half size 2 cm)
    cube = groups["cube"].means
    assert len(cube) > 50 and np.abs(cube).max() < 0.025 and np.abs(cube).max(axis=1).min() > 0.012


def _scene_with(tmp: Path, entries: list[dict], mode: str) -> Scene:
    text = SCENE.read_text().replace('name = "front"', f'name = "front"\nmode = "{mode}"')
    for e in entries:
        text += f'\n[[splats]]\npath = "{Path(e["path"]).resolve()}"\nbody = "{e["body"]}"\n'
    path = tmp / f"scene_{mode}.toml"
    path.write_text(text)
    return Scene(load_scene(path))


@pytest.mark.parametrize("mode", ["splat", "hybrid"])
def test_the_imported_twin_renders_through_the_camera_interface(scanned, mode):
    out, tmp, _, world = scanned
    entries = tomllib.loads((out / "splats.toml").read_text())["splats"]
    robot_entries = [e for e in entries if e["body"] != "world"] if mode == "hybrid" else entries
    twin = _scene_with(tmp, robot_entries, mode)
    size = {"front": ImageSize(height=96, width=96)}
    data = twin.nominal_data()
    renderer = TwinRenderer(twin, size)
    img = renderer.rgb(data, "front")
    assert img.shape == (96, 96, 3) and img.std() > 10
    if mode == "splat":  # everything from the scan: the image of the scan in the sim's frame, re-imported
        rgb, depth = renderer.backdrop(data, "front")
        cam = twin.model.camera("front").id
        f = SplatRasterizer(world, device="cpu").render(camera_views(twin.model, data, cam, 96, 96), 96, 96,
                                                        mesh_depth=depth[None], mesh_rgb=rgb[None])
        assert psnr(img, f.rgb_uint8()[0]) > 35  # 44.9 dB when made
    # the robot's scan follows the sim: move the arm, the picture changes where the arm is
    moved = mujoco.MjData(twin.model)
    twin.binding.set_home(moved, twin.binding.home + np.array([0.6, 0.3, 0, -0.4, 0, 0.3, 0][:len(twin.binding.home)]))
    mujoco.mj_forward(twin.model, moved)
    again = TwinRenderer(twin, size).rgb(moved, "front")
    assert psnr(again, img) < 30


def test_a_scan_that_does_not_register_is_a_one_line_error(scanned, tmp_path, capsys):
    """Random points are no scan of the cell: `splat import` says so (exit 2), it is not reported as a bug."""
    _, _, _, world = scanned
    rng = np.random.default_rng(1)
    noise = Splats(rng.uniform(-1, 1, world.means.shape).astype(np.float32), world.quats, world.scales,
                   world.opacities, world.sh)
    path = write_ply(noise, tmp_path / "noise.ply")
    assert main(["splat", "import", str(path), "--scene", str(SCENE), "--out", str(tmp_path / "o"),
                 "--scale", "1.6"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("splat import: [")]
    assert len(err) == 1 and "does not register to panda" in err[0], err
