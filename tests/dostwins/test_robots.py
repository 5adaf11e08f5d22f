"""Every registered robot loads offline from its asset package, compiles, and holds its home pose."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dostwins.robots import get_robot, robot_names
from dostwins.robots.ik import RobotIK

from .helpers import bare_scene

ROBOTS = ["aloha", "panda", "ur5e", "widowx"]


def test_the_registry_holds_the_four_robots():
    assert robot_names() == ROBOTS
    with pytest.raises(KeyError, match="no robot 'kuka'; robots are aloha, panda, ur5e, widowx"):
        get_robot("kuka")


@pytest.mark.parametrize("name", ROBOTS)
def test_robot_holds_its_home_pose(name):
    scene = bare_scene(name)
    m = scene.model
    d = mujoco.MjData(m)
    scene.reset(d, np.random.default_rng(0))
    b = scene.binding
    home = b.joint_positions(d).copy()
    np.testing.assert_allclose(home, b.home, atol=1e-9)
    mujoco.mj_step(m, d, nstep=int(2.0 / m.opt.timestep))  # 2 s under gravity with home targets
    err = np.abs(b.joint_positions(d) - home)
    assert err.max() < 0.03, (name, err)
    assert np.abs(d.qvel).max() < 0.05
    for arm in range(len(b.arms)):
        assert b.gripper_opening(d, arm) > 0.9  # home is open


@pytest.mark.parametrize("name", ROBOTS)
def test_grippers_open_and_close(name):
    scene = bare_scene(name)
    m, d = scene.model, mujoco.MjData(scene.model)
    scene.reset(d, np.random.default_rng(0))
    b = scene.binding
    d.ctrl[b.grip_actuators] = b.gripper_ctrl(np.zeros(len(b.arms)))
    mujoco.mj_step(m, d, nstep=500)
    assert all(b.gripper_opening(d, a) < 0.1 for a in range(len(b.arms)))
    d.ctrl[b.grip_actuators] = b.gripper_ctrl(np.ones(len(b.arms)))
    mujoco.mj_step(m, d, nstep=500)
    assert all(b.gripper_opening(d, a) > 0.9 for a in range(len(b.arms)))


@pytest.mark.parametrize("name", ROBOTS)
def test_home_points_the_tool_down_and_ik_reaches_nearby(name):
    robot = get_robot(name)
    ik = RobotIK(robot)
    home = np.concatenate([a.home for a in robot.arms])
    poses = ik.forward(home)
    if name != "aloha":  # the tabletop arms' home tools point straight down
        for _p, q in poses:
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, q)
            tool_axis = R.reshape(3, 3)[:, 0 if name == "widowx" else 2]  # the WidowX's tool points along x
            assert tool_axis[2] < -0.99, tool_axis
    targets = [(p + [0.03, -0.02, -0.04], q) for p, q in poses]
    sol = ik.solve(home, targets, iterations=60)
    for (p, _q), (tp, _tq) in zip(ik.forward(sol), targets, strict=True):
        assert np.linalg.norm(p - tp) < 2e-3


def test_robot_specs_describe_their_layout():
    panda = get_robot("panda")
    assert panda.dof == 7 and panda.arms[0].ee_site == "tcp" and panda.wrist_cameras == {"wrist": "wrist"}
    aloha = get_robot("aloha")
    assert [a.name for a in aloha.arms] == ["left", "right"] and aloha.dof == 12
