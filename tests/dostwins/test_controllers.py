"""Controllers track references; calibration files change the drive; delays delay."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from dostwins.env import TwinEnv
from dostwins.geometry import axis_angle_quat, quat_distance, quat_mul
from dostwins.robots.calibration import Calibration, CalibrationError
from dostwins.robots import get_robot
from dostwins.robots.gripper_drive import finger_geoms, gripper_actuators

from .helpers import bare_scene


@pytest.fixture(scope="module")
def envs():
    return {c: TwinEnv("pick_cube", robot="panda", controller=c, render=False) for c in ("joint", "ee_delta", "ee_abs")}


def test_joint_controller_tracks_a_joint_trajectory(envs):
    env = envs["joint"]
    env.reset(0)
    b = env.scene.binding
    q0 = b.joint_positions(env.data).copy()
    errs = []
    for t in range(40):
        ref = q0 + 0.25 * np.sin(np.arange(7) + t * 2 * math.pi / 40) * np.r_[1, 1, 1, 1, 1, 1, 1]
        env.step(np.r_[ref, 1.0])
        errs.append(np.abs(b.joint_positions(env.data) - ref).max())
    assert max(errs[5:]) < 0.05, max(errs[5:])  # one 0.1 s step of lag on a slow sine


def test_ee_delta_tracks_a_square_and_holds_still(envs):
    env = envs["ee_delta"]
    env.reset(0)
    b = env.scene.binding
    start, q = b.ee_pose(env.data, 0)
    corners = [start + d for d in ([0.08, 0, 0], [0.08, 0.08, 0], [0, 0.08, -0.05], [0, 0, 0])]
    for c in corners:
        for _ in range(15):
            env.step(env.controller.action_for(env.data, [(c, q)], [1.0]))
        p, qq = b.ee_pose(env.data, 0)
        assert np.linalg.norm(p - c) < 0.01 and quat_distance(qq, q) < 0.05
    before = b.ee_pose(env.data, 0)[0]
    for _ in range(20):
        env.step(np.zeros(7, dtype=np.float32) + np.r_[np.zeros(6), 1.0])  # zero deltas hold the pose
    assert np.linalg.norm(b.ee_pose(env.data, 0)[0] - before) < 0.003


def test_ee_abs_reaches_poses(envs):
    env = envs["ee_abs"]
    env.reset(0)
    b = env.scene.binding
    p0, q0 = b.ee_pose(env.data, 0)
    target = (p0 + [0.05, -0.1, -0.08], quat_mul(axis_angle_quat([0, 0, 1], 0.6), q0))
    for _ in range(25):
        env.step(env.controller.action_for(env.data, [target], [0.0]))
    p, q = b.ee_pose(env.data, 0)
    assert np.linalg.norm(p - target[0]) < 0.01 and quat_distance(q, target[1]) < 0.05
    assert b.gripper_opening(env.data, 0) < 0.1
    # the recorded state reads the pose the same way the action states it (xyz + rpy, home-relative)
    state = env.controller.state(env.data)
    np.testing.assert_allclose(state[:6], env.controller.action_for(env.data, [(p, q)], [0.0])[:6], atol=1e-5)


def test_bad_actions_are_refused(envs):
    env = envs["ee_delta"]
    env.reset(0)
    with pytest.raises(ValueError, match="ee_delta action has 3 values, expected 7"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(7, np.nan))
    lo, hi = env.controller.action_bounds()
    assert lo.shape == (7,) and hi[0] == pytest.approx(0.05) and hi[-1] == 1.0


def test_calibration_overrides_the_drive(tmp_path):
    cal = tmp_path / "panda.toml"
    cal.write_text('robot = "panda"\ndelay_s = 0.04\n[joints.joint1]\nkp = 1234.0\nkv = 56.0\n'
                   'damping = 2.0\narmature = 0.3\nfrictionloss = 0.5\n')
    env = TwinEnv("pick_cube", robot="panda", controller="joint", render=False, calibration=cal)
    m = env.model
    a = m.actuator("robot/actuator1").id
    dof = m.jnt_dofadr[m.joint("robot/joint1").id]
    assert (m.actuator_gainprm[a, 0], m.actuator_biasprm[a, 1], m.actuator_biasprm[a, 2]) == (1234.0, -1234.0, -56.0)
    assert (m.dof_damping[dof], m.dof_armature[dof], m.dof_frictionloss[dof]) == (2.0, 0.3, 0.5)
    assert env.drive.delay_steps == 20
    # the delay holds the old target for 40 ms of the 100 ms control period
    env.reset(0)
    b = env.scene.binding
    before = env.data.ctrl[b.arm_actuators].copy()
    target = before.copy()
    target[3] += 0.3
    env.drive.run(env.data, target, env.data.ctrl[b.grip_actuators].copy(), 19)
    assert env.data.ctrl[b.arm_actuators][3] == before[3]  # not yet
    env.drive.run(env.data, target, env.data.ctrl[b.grip_actuators].copy(), 2)
    assert env.data.ctrl[b.arm_actuators][3] == pytest.approx(target[3])


def test_calibration_round_trip_and_errors(tmp_path):
    panda = get_robot("panda")
    env = TwinEnv("pick_cube", robot="panda", controller="joint", render=False)
    cal = Calibration.read(env.model, panda)
    assert cal.joints["joint1"]["kp"] == pytest.approx(4500.0)
    (tmp_path / "c.toml").write_text(cal.to_toml())
    back = Calibration.load(tmp_path / "c.toml", panda)
    assert back.joints == cal.joints
    for text, match in [('robot = "ur5e"\n', "calibrates 'ur5e', the scene's robot is 'panda'"),
                        ('robot = "panda"\n[joints.elbow]\nkp = 1.0\n', "not an arm joint of panda"),
                        ('robot = "panda"\n[joints.joint1]\nkp = -1.0\n', "must be a number >= 0"),
                        ('robot = "panda"\ndelay_s = 2\n', "delay_s must be"),
                        ("robot = ", "not valid TOML")]:
        (tmp_path / "bad.toml").write_text(text)
        with pytest.raises(CalibrationError, match=match):
            Calibration.load(tmp_path / "bad.toml", panda)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        Calibration.load(tmp_path / "none.toml", panda)


@pytest.mark.parametrize("robot", ["panda", "ur5e"])  # a finger tendon 0..255; a linkage tendon with an offset
def test_gripper_calibration_sets_the_drive_and_the_finger_friction(tmp_path, robot):
    plain = bare_scene(robot)
    spec = get_robot(robot)
    a = int(gripper_actuators(plain.model, spec)[0])
    kp, kv = (float(k * -plain.model.actuator_biasprm[a, i]) for k, i in ((1.5, 1), (1.25, 2)))
    cal = tmp_path / "cal.toml"
    cal.write_text(f'robot = "{robot}"\n[gripper]\nkp = {kp!r}\nkv = {kv!r}\nforcerange = [-20.0, 20.0]\n'
                   'finger_friction = [1.6, 0.01, 0.0002]\n')
    scene = bare_scene(robot, robot_calibration=cal)
    m, m0 = scene.model, plain.model
    assert (m.actuator_biasprm[a, 1], m.actuator_biasprm[a, 2]) == (-kp, -kv)
    assert m.actuator_forcelimited[a] and list(m.actuator_forcerange[a]) == [-20.0, 20.0]
    # a command means the same finger position: the command -> target map scales with kp
    np.testing.assert_allclose(m.actuator_gainprm[a, 0], 1.5 * m0.actuator_gainprm[a, 0])
    np.testing.assert_allclose(m.actuator_biasprm[a, 0], 1.5 * m0.actuator_biasprm[a, 0])
    fingers = finger_geoms(m, spec)
    assert len(fingers) >= 2
    np.testing.assert_array_equal(m.geom_friction[fingers], np.tile([1.6, 0.01, 0.0002], (len(fingers), 1)))
    others = np.setdiff1d(np.arange(m.ngeom), fingers)
    np.testing.assert_array_equal(m.geom_friction[others], m0.geom_friction[others])
    # stepped: closing on nothing pushes at the force limit; half open settles where it did before
    openings, forces = [], []
    for sc in (scene, plain):
        d = mujoco.MjData(sc.model)
        sc.reset(d, np.random.default_rng(0))
        d.ctrl[sc.binding.grip_actuators] = sc.binding.gripper_ctrl(np.zeros(1))
        f = []
        for _ in range(50):
            mujoco.mj_step(sc.model, d, nstep=2)
            f.append(abs(d.actuator_force[a]))
        forces.append(max(f))
        d.ctrl[sc.binding.grip_actuators] = sc.binding.gripper_ctrl(np.full(1, 0.5))
        mujoco.mj_step(sc.model, d, nstep=1000)
        openings.append(sc.binding.gripper_opening(d, 0))
    assert forces[0] == pytest.approx(20.0) and forces[1] > 20.0
    assert 0.2 < openings[0] < 0.8 and openings[0] == pytest.approx(openings[1], abs=0.03)
    # read back as the file says, and written out so that it reads back the same
    back = Calibration.read(m, spec)
    assert back.gripper == {"kp": kp, "kv": kv, "forcerange": [-20.0, 20.0], "finger_friction": [1.6, 0.01, 0.0002]}
    (tmp_path / "back.toml").write_text(back.to_toml())
    again = Calibration.load(tmp_path / "back.toml", spec)
    assert again.gripper == back.gripper and again.joints == back.joints


def test_gripper_calibration_errors_name_the_file_and_field(tmp_path):
    panda = get_robot("panda")
    for text, match in [("[gripper]\nkd = 1.0\n", r"bad\.toml: gripper\.kd: unknown \(fields: kp, kv, forcerange, "
                                                   r"finger_friction\)"),
                        ("[grippers]\nkp = 1.0\n", r"bad\.toml: grippers: unknown field \(fields: robot, delay_s, "
                                                    r"joints, gripper\)"),
                        ("gripper = 3\n", r"bad\.toml: \[gripper\] must be a table"),
                        ("[gripper]\nkp = 0\n", r"bad\.toml: gripper\.kp must be a number > 0, got 0"),
                        ("[gripper]\nkv = -1.0\n", r"gripper\.kv must be a number >= 0"),
                        ("[gripper]\nforcerange = [5.0, -5.0]\n", r"gripper\.forcerange must be \[lo, hi\] with "
                                                                   r"lo < hi"),
                        ("[gripper]\nfinger_friction = [1.0, 0.1]\n", r"gripper\.finger_friction must be \[slide, "
                                                                        r"torsion, roll\]")]:
        (tmp_path / "bad.toml").write_text('robot = "panda"\n' + text)
        with pytest.raises(CalibrationError, match=match):
            Calibration.load(tmp_path / "bad.toml", panda)


def test_physics_and_control_rates_are_independent():
    env = TwinEnv("pick_cube", robot="widowx", controller="joint", render=False)
    assert env.model.opt.timestep == 0.002 and env.task.control_hz == 10 and env.substeps == 50
    env.reset(0)
    t0 = env.data.time
    env.step(np.r_[env.scene.binding.home, 1.0])
    assert env.data.time - t0 == pytest.approx(0.1)


def test_shipped_calibration_file_matches_the_model():
    from dostwins.assets import REPO_ASSETS

    path = REPO_ASSETS.parent / "calibration" / "panda" / "menagerie.toml"
    plain = TwinEnv("pick_cube", robot="panda", render=False)
    calibrated = TwinEnv("pick_cube", robot="panda", render=False, calibration=path)
    for field in ("actuator_gainprm", "actuator_biasprm", "actuator_forcerange", "actuator_forcelimited",
                  "dof_damping", "dof_armature", "dof_frictionloss", "geom_friction"):
        np.testing.assert_array_equal(getattr(plain.model, field), getattr(calibrated.model, field))
    assert calibrated.scene.calibration.source == str(path)
