"""Excitation trajectories: within the limits, safe in the cell, seeded, written as CSV + Dexdata-compatible JSON,
and played in the twin as a real controller's log (``dostwins excite``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dostwins.calib.cell import cell_scene
from dostwins.calib.excite import ExciteConfig, check_trajectory, design, excitation, read_trajectory, write_trajectory
from dostwins.calib.logs import controller_names, joint_columns, name_table, read_log
from dostwins.calib.playback import record_log
from dostwins.cli import main
from dostwins.scene.build import Scene
from dostwins.scene.spec import scene_from_dict

CFG = ExciteConfig(seconds=8.0, rate=250.0, seed=3, amplitude=0.3, max_velocity=0.8, max_acceleration=6.0)


@pytest.fixture(scope="module")
def panda():
    return cell_scene("panda")


def test_within_limits_at_rest_at_both_ends_and_seeded(panda):
    traj = excitation(CFG, panda)
    q, t = traj.q_cmd[:, :7], traj.t
    home = panda.binding.home
    dt = 1 / CFG.rate
    v = np.gradient(q, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    assert traj.names == [f"joint{i}" for i in range(1, 8)] + ["gripper"] and len(t) == 2001
    assert np.abs(q - home).max() <= CFG.amplitude * traj.info["amplitude_scale"] + 1e-9
    assert np.abs(v).max() <= CFG.max_velocity * 1.001 and np.abs(a).max() <= CFG.max_acceleration * 1.001
    assert np.abs(q - home).max(axis=0).min() > 0.05  # every joint moves
    np.testing.assert_allclose(q[0], home, atol=1e-12)
    np.testing.assert_allclose(q[-1], home, atol=1e-12)
    assert np.abs(v[:2]).max() < 5e-3 and np.abs(v[-2:]).max() < 5e-3  # the ramps start and end at rest
    g = traj.q_cmd[:, 7]
    assert g.min() == 0.0 and g.max() == 1.0 and g[0] == g[-1] == 1.0
    # joints move independently (interleaved harmonics): their motions are nearly uncorrelated
    c = np.corrcoef((q - home).T)
    assert np.abs(c[~np.eye(7, dtype=bool)]).max() < 0.3
    # seeded: the same trajectory again, another seed another one
    np.testing.assert_array_equal(excitation(CFG, panda).q_cmd, traj.q_cmd)
    other = design(ExciteConfig(**{**CFG.__dict__, "seed": 4}), panda)
    assert np.abs(other.q_cmd - traj.q_cmd).max() > 0.05


def test_only_the_named_joints_move(panda):
    traj = design(ExciteConfig(seconds=4, rate=100, joints=("joint2", "joint6")), panda)
    moved = np.abs(traj.q_cmd[:, :7] - panda.binding.home).max(axis=0) > 1e-9
    assert moved.tolist() == [False, True, False, False, False, True, False]
    with pytest.raises(ValueError, match="excite: no arm joint 'joint9' on panda"):
        design(ExciteConfig(seconds=4, joints=("joint9",)), panda)


def test_the_collision_check_shrinks_the_motion_near_an_obstacle():
    free = cell_scene("panda")
    tcp = free.nominal_data().site_xpos[free.binding.arms[0].site]
    # a post 25 cm beside the tool at home: the hand (about 20 cm across) passes it within a few centimetres
    post = {"name": "post", "fixed": True, "pos": [float(tcp[0]), float(tcp[1]) + 0.25, 0.751],
            "geoms": [{"shape": "box", "size": [0.02, 0.02, 0.4], "pos": [0, 0, 0.4]}]}
    cell = Scene(scene_from_dict({"name": "cell", "robot": {"name": "panda"}, "objects": [post]}))
    cfg = ExciteConfig(seconds=8.0, rate=100.0, amplitude=0.5)
    unchecked = design(cfg, cell)
    problem = check_trajectory(unchecked, cell, cfg.clearance, cfg.tcp_height)
    assert problem is not None and "post" in problem and "within 0.03 m" in problem
    assert check_trajectory(unchecked, free, cfg.clearance, cfg.tcp_height) is None
    safe = excitation(cfg, cell)
    assert safe.info["amplitude_scale"] < 1.0
    assert check_trajectory(safe, cell, cfg.clearance, cfg.tcp_height) is None
    # the floor above the table: the tool is 0.28 m above it at home, so a 0.3 m floor is refused
    problem = check_trajectory(unchecked, free, cfg.clearance, 0.3)
    assert problem.startswith("at t=0.00 s the tool centre point of arm 'arm' is 0.2") and "floor is 0.3 m" in problem


def test_files_csv_and_dexdata_json(tmp_path):
    aloha = cell_scene("aloha")
    traj = excitation(ExciteConfig(seconds=4.0, rate=50.0, amplitude=0.2), aloha)
    csv_path, js = write_trajectory(traj, tmp_path / "traj.csv", aloha.robot)
    header = csv_path.read_text().splitlines()[0].split(",")
    joints, grippers = joint_columns(aloha.robot)
    assert header == ["t"] + [f"q_cmd.{j}" for j in joints + grippers]
    doc = json.loads(js.read_text())
    assert doc["format"] == "dostwins-excitation" and doc["controller"] == "joint" and doc["fps"] == 50  # exact
    assert doc["action_names"] == controller_names(aloha.robot)  # left/waist, ..., left/gripper, right/waist, ...
    actions = np.asarray(doc["actions"])
    np.testing.assert_allclose(actions[:, :6], traj.q_cmd[:, :6], atol=1e-8)
    np.testing.assert_allclose(actions[:, 6], traj.q_cmd[:, 12], atol=1e-8)  # the left gripper after its joints
    np.testing.assert_allclose(actions[:, 7:13], traj.q_cmd[:, 6:12], atol=1e-8)
    back = read_trajectory(csv_path, (joints, grippers), name_table(aloha.robot))
    np.testing.assert_allclose(back.q_cmd, traj.q_cmd, atol=1e-8)
    # the two grippers cycle out of phase
    assert np.abs(traj.q_cmd[:, 12] - traj.q_cmd[:, 13]).max() > 0.9


def test_playback_logs_each_tick(panda):
    traj = design(ExciteConfig(seconds=3.0, rate=500.0), panda)
    log = record_log(traj, panda, noise_std=1e-4, seed=1)
    assert log.names == traj.names and len(log) == len(traj.t)
    np.testing.assert_array_equal(log.q_cmd, traj.q_cmd)
    np.testing.assert_allclose(log.q_meas[0, :7], traj.q_cmd[0, :7], atol=0.02)  # at rest, sagging a little
    err = np.sqrt(((log.q_meas[:, :7] - log.q_cmd[:, :7]) ** 2).mean())
    assert 1e-4 < err < 0.05  # it tracks, with lag
    noisy = log.q_meas - record_log(traj, panda).q_meas
    assert 0.5e-4 < noisy.std() < 2e-4
    with pytest.raises(ValueError, match="not a whole number of the twin's physics steps"):
        record_log(design(ExciteConfig(seconds=2.0, rate=300.0), panda), panda)


def test_cli_excite_with_a_dry_run_on_a_perturbed_cell(tmp_path, capsys):
    out = tmp_path / "traj.csv"
    assert main(["excite", "--robot", "panda", "--seconds", "3", "--rate", "100", "--out", str(out),
                 "--record", str(tmp_path / "log.csv"), "--perturb", "5", "--noise", "1e-5"]) == 0
    text = capsys.readouterr().out
    assert "traj.csv: 301 rows at 100 Hz" in text and "log.truth.toml" in text
    (log,) = read_log(tmp_path / "log.csv", cell_scene("panda").robot)
    assert len(log) == 301 and log.qd_meas is not None
    assert "delay_s" in (tmp_path / "log.truth.toml").read_text()
    assert main(["excite", "--robot", "panda", "--out", str(tmp_path / "t.txt")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["excite", "--robot", "panda", "--out", str(out), "--perturb", "1"]) == 2
    assert "go with --record" in capsys.readouterr().err
    assert main(["excite", "--robot", "nope", "--out", str(out)]) == 2
