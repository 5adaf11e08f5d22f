"""Controllers track references; calibration files change the drive; delays delay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dostwins.env import TwinEnv
from dostwins.geometry import axis_angle_quat, quat_distance, quat_mul
from dostwins.robots.calibration import Calibration, CalibrationError
from dostwins.robots import get_robot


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
    for field in ("actuator_gainprm", "actuator_biasprm", "dof_damping", "dof_armature", "dof_frictionloss"):
        np.testing.assert_array_equal(getattr(plain.model, field), getattr(calibrated.model, field))
    assert calibrated.scene.calibration.source == str(path)
