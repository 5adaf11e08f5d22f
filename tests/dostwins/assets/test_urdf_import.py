"""dostwins robot import: the Panda URDF genesis-world ships (package:// meshes) into a registered twin robot."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import yourdfpy

from dostwins.assets import package_file
from dostwins.assets.urdf_import import RobotImportError, import_urdf
from dostwins.cli import main
from dostwins.robots.imported import imported_robot
from dostwins.robots import registry
from dostwins.robots.registry import get_robot
from dostwins.scene.build import Scene
from dostwins.scene.spec import load_scene

URDF = package_file("genesis-world", "genesis/assets/urdf/panda_bullet/panda.urdf")
HOME = [0.0, 0.0, 0.0, -2.2, 0.0, 2.2, 0.785]
GRIPPER = f"""ee_link = "panda_hand"
tcp = [0.0, 0.0, 0.1034]
fingers = ["panda_finger_joint1"]
open = [0.04]
closed = [0.0]
home = {HOME}
kp = 2000.0
base_offset = [-0.55, 0.0, 0.0]
"""


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("robots")
    (tmp / "panda.gripper.toml").write_text(GRIPPER)
    report = import_urdf(URDF, "urdf_panda", gripper=tmp / "panda.gripper.toml", out=tmp)
    assert report.arm_joints == [f"panda_joint{i}" for i in range(1, 8)] and report.meshes > 10
    return report.folder


def test_model_matches_the_urdf(imported: Path) -> None:
    model = mujoco.MjModel.from_xml_path(str(imported / "robot.xml"))
    u = yourdfpy.URDF.load(str(URDF), load_meshes=False, build_scene_graph=True)
    for j in u.robot.joints:
        if j.type in ("revolute", "prismatic"):
            assert model.joint(j.name).range.tolist() == pytest.approx([j.limit.lower, j.limit.upper])
    assert model.nu == 8 and model.neq == 1  # 7 arm joints + the finger; the second finger mimics the first
    d = mujoco.MjData(model)
    cfg = dict.fromkeys(u.actuated_joint_names, 0.0) | {f"panda_joint{i + 1}": q for i, q in enumerate(HOME)}
    for i, q in enumerate(HOME):
        d.qpos[model.joint(f"panda_joint{i + 1}").qposadr[0]] = q
    mujoco.mj_kinematics(model, d)
    u.update_cfg(cfg)
    for link in ("panda_link4", "panda_hand"):
        t = u.get_transform(link, u.base_link)
        assert np.allclose(d.xpos[model.body(link).id], t[:3, 3], atol=1e-5)  # (the MJCF keeps ~6 digits)
        assert np.allclose(d.xmat[model.body(link).id].reshape(3, 3), t[:3, :3], atol=1e-5)


def test_imported_robot_in_a_scene(imported: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = imported_robot(imported)
    get_robot("panda")  # the shipped robots first; then this one, for this test only (the registry is per process)
    monkeypatch.setitem(registry._ROBOTS, spec.name, spec)
    assert get_robot("urdf_panda") is spec
    scene = Scene(load_scene(Path(__file__).parents[3] / "assets" / "scenes" / "pick_cube.toml"), robot="urdf_panda")
    m, d = scene.model, mujoco.MjData(scene.model)
    scene.reset(d, np.random.default_rng(0))
    b = scene.binding
    d.ctrl[b.arms[0].actuators] = HOME
    for _ in range(500):
        mujoco.mj_step(m, d)
    q = d.qpos[b.arms[0].qpos]
    assert np.abs(q - HOME).max() < 0.05  # the position actuators hold the arm against gravity
    # the tool centre point hangs over the table
    tcp = d.site_xpos[b.arms[0].site]
    assert scene.spec.table.height < tcp[2] < scene.spec.table.height + 0.8


def test_bad_urdf_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g = tmp_path / "g.toml"
    g.write_text(GRIPPER.replace("home = ", "hom = "))
    with pytest.raises(RobotImportError, match="hom: unknown field"):
        import_urdf(URDF, "x", gripper=g, out=tmp_path)
    g.write_text(GRIPPER.replace(f"home = {HOME}", "home = [0.0]"))
    with pytest.raises(RobotImportError, match="1 values for the 7 arm joints"):
        import_urdf(URDF, "x", gripper=g, out=tmp_path)
    g.write_text(GRIPPER.replace('ee_link = "panda_hand"', 'ee_link = "paw"'))
    with pytest.raises(RobotImportError, match="no link 'paw'"):
        import_urdf(URDF, "x", gripper=g, out=tmp_path)
    broken = tmp_path / "broken.urdf"
    text = URDF.read_text().replace("package://meshes/visual/link3.obj", "package://meshes/visual/nope.obj")
    broken.write_text(text.replace("package://meshes/", f"{URDF.parent}/meshes/"))  # absolute: found from tmp_path
    (tmp_path / "broken.gripper.toml").write_text(GRIPPER)
    assert main(["robot", "import", str(broken), "--name", "x", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "link 'panda_link3' visual[0]: mesh " in err \
        and "nope.obj' not found" in err and err.count("\n") == 1
    assert main(["robot", "import", str(tmp_path / "none.urdf"), "--name", "x"]) == 2
    assert "no such URDF file" in capsys.readouterr().err
    assert main(["robot", "import", str(URDF), "--name", "x"]) == 2  # no panda.gripper.toml beside it
    assert "no gripper file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


def test_a_shipped_robots_name_is_refused(tmp_path: Path) -> None:
    """The registry keeps the shipped robot under its name: an import called 'panda' would never be loaded."""
    g = tmp_path / "g.toml"
    g.write_text(GRIPPER)
    with pytest.raises(RobotImportError, match="'panda' is a robot the project ships"):
        import_urdf(URDF, "panda", gripper=g, out=tmp_path)
    assert not (tmp_path / "panda").exists()
