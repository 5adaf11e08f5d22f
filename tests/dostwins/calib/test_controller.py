"""Controller calibration: the replay reproduces the twin's drive exactly, the fit recovers a perturbed cell's
parameters from its logs (real MuJoCo), says what the data did not excite, and writes the calibration file,
fit.json and the report (``dostwins calibrate controller``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dostwins.calib.cell import cell_scene
from dostwins.calib.controller import ControllerCalibConfig, calibrate_controller, fit_json_path, split_segments
from dostwins.calib.excite import ExciteConfig, design, excitation
from dostwins.calib.logs import LogError, write_csv
from dostwins.calib.perturb import perturbed_calibration
from dostwins.calib.playback import record_log
from dostwins.calib.rollouts import TwinReplay
from dostwins.calib.sysid_fit import DriveFit, calibration_of, drive_parameters
from dostwins.cli import main
from dostwins.robots.calibration import Calibration


@pytest.fixture(scope="module")
def nominal():
    return cell_scene("panda")


def cell_with(nominal, seed: int, joints: tuple[str, ...], fields: tuple[str, ...]) -> Calibration:
    """A perturbed cell where only ``fields`` of ``joints`` (and the delay) differ from nominal."""
    drawn = perturbed_calibration(nominal, seed)
    base = Calibration.read(nominal.model, nominal.robot)
    for j in joints:
        for f in fields:
            base.joints[j][f] = drawn.joints[j][f]
    base.delay_s = drawn.delay_s
    base.source = drawn.source
    return base


def test_replay_reproduces_the_twins_drive_exactly(nominal):
    """A log the twin's JointDrive recorded, replayed segment by segment with the same parameters written through
    the fit's path (Calibration.apply, delay in whole physics steps): the same joints to solver precision."""
    truth = perturbed_calibration(nominal, 2)
    real = cell_scene("panda", calibration=truth)
    log = record_log(design(ExciteConfig(seconds=4.0, rate=500.0), nominal), real)
    replay = TwinReplay(nominal, [log], segment_s=2.0)
    base = Calibration.read(nominal.model, nominal.robot)
    specs, _ = drive_parameters(replay, base, ("kp", "kv", "damping", "armature", "frictionloss", "delay"),
                                [f"joint{i}" for i in range(1, 8)], 0.2)
    fit = DriveFit(replay, base, specs, [0, 1], progress=False)
    values = {s.name: (truth.delay_s / replay.h if s.joint is None else
                       truth.gripper[s.field] if s.joint == "gripper" else
                       truth.joints[s.joint][s.field] + (truth.joints[s.joint]["damping"]
                                                         - base.joints[s.joint]["damping"]) * (s.field == "kv"))
              for s in specs}
    assert values["delay"] == round(values["delay"]) == 18  # 36 ms
    # kv carries kv + damping (damping held nominal): the same dynamics as the truth's split
    preds = fit.predict([values], [0, 1])[0]
    for s, p in enumerate(preds):
        np.testing.assert_allclose(p, replay.measured(s), atol=1e-7)
    # the calibration written from these values, applied to a fresh scene, is the same model
    cal = calibration_of(base, specs, values, replay.h)
    assert cal.delay_s == pytest.approx(truth.delay_s)
    again = cell_scene("panda", calibration=cal)
    for f in ("actuator_gainprm", "dof_armature", "dof_frictionloss"):
        np.testing.assert_array_equal(getattr(again.model, f), getattr(real.model, f))
    b = nominal.binding
    dofs, acts = np.concatenate([a.dof for a in b.arms]), b.arm_actuators
    c = [-m.actuator_biasprm[acts, 2] + m.dof_damping[dofs] for m in (again.model, real.model)]
    np.testing.assert_allclose(c[0], c[1], rtol=1e-12)  # kv + damping: the one velocity term the data fix
    # the relaxed delay is continuous and equals the drive's at whole steps
    np.testing.assert_array_equal(replay.control(0, 18.0), replay.control(0, 18))
    mid = replay.control(0, 18.5)
    np.testing.assert_allclose(mid, 0.5 * (replay.control(0, 18.0) + replay.control(0, 19.0)))


@pytest.fixture(scope="module")
def short_logs(nominal, tmp_path_factory):
    """6 s of 500 Hz logs of a cell whose joint2/joint4 gains and delay differ from nominal."""
    truth = cell_with(nominal, 7, ("joint2", "joint4"), ("kp", "kv"))
    traj = design(ExciteConfig(seconds=6.0, rate=500.0, seed=1, joints=("joint2", "joint4", "joint6")), nominal)
    log = record_log(traj, cell_scene("panda", calibration=truth), noise_std=1e-5, seed=2)
    path = write_csv(log, tmp_path_factory.mktemp("logs") / "cell.csv")
    return truth, path


def test_short_recovery_of_two_joints_and_the_delay(nominal, short_logs, tmp_path, capsys):
    truth, path = short_logs
    out = tmp_path / "cal" / "panda.toml"
    cfg = ControllerCalibConfig(robot="panda", fit=("kp", "kv", "damping", "delay"), joints=("joint2", "joint4"),
                                segment_s=1.5, holdout=0.25, seed=0)
    doc = calibrate_controller([path], out, cfg, report=tmp_path / "report")
    p = doc["parameters"]
    for j in ("joint2", "joint4"):
        assert p[f"{j}.kp"]["value"] == pytest.approx(truth.joints[j]["kp"], rel=0.02)
        assert p[f"{j}.kv"]["value"] == pytest.approx(truth.joints[j]["kv"], rel=0.02)
        assert p[f"{j}.kp"]["status"] == "identified" and p[f"{j}.kp"]["ci95"][0] < p[f"{j}.kp"]["value"]
    assert p["delay"]["value"] == pytest.approx(truth.delay_s, abs=1e-9) and p["delay"]["resolution_s"] == 0.002
    assert "damping" in doc["held"] and "kv + damping" in doc["held"]["damping"]
    assert doc["holdout_rmse_factor"] > 10 and len(doc["segments"]["holdout"]) == 1
    assert set(doc["rmse"]["holdout"]["before"]) == {f"joint{i}" for i in range(1, 8)} | {"gripper"}
    # the calibration file: the existing format, every joint (nominal where not fitted), loadable by a scene
    cal = Calibration.load(out, nominal.robot)
    assert cal.joints["joint2"]["kp"] == pytest.approx(truth.joints["joint2"]["kp"], rel=0.02)
    assert cal.joints["joint1"] == Calibration.read(nominal.model, nominal.robot).joints["joint1"]
    assert cal.delay_s == pytest.approx(truth.delay_s)
    assert cal.gripper == Calibration.read(nominal.model, nominal.robot).gripper  # not fitted: nominal
    assert json.loads(fit_json_path(out).read_text())["parameters"] == p
    html = (tmp_path / "report" / "report.html").read_text()
    assert "data:image/png;base64," in html and "joint4.kv" in html and "<script" not in html and "http" not in html
    err = capsys.readouterr().err
    assert "calibrate controller: delay scan:" in err and "iterations" in err and "cost" in err


def test_deterministic_for_a_seed_and_the_holdout_follows_it(short_logs, tmp_path):
    _truth, path = short_logs
    cfg = ControllerCalibConfig(robot="panda", fit=("kp",), joints=("joint2",), segment_s=1.5, seed=3, max_iters=8)
    a = calibrate_controller([path], tmp_path / "a.toml", cfg, progress=False)
    b = calibrate_controller([path], tmp_path / "b.toml", cfg, progress=False)
    assert a["parameters"] == b["parameters"] and a["rmse"] == b["rmse"] and a["cost"] == b["cost"]
    assert a["segments"]["holdout"] == split_segments(4, 0.25, 3)[1] != split_segments(4, 0.25, 4)[1]


def test_what_the_data_did_not_excite_is_said_and_left_at_nominal(nominal, tmp_path):
    truth = cell_with(nominal, 3, ("joint6",), ("kv", "frictionloss"))
    # joint 6 moves, the gripper stays open against its stop the whole time
    traj = design(ExciteConfig(seconds=4.0, rate=250.0, joints=("joint6",), gripper_period_s=0), nominal)
    log = record_log(traj, cell_scene("panda", calibration=truth), noise_std=2e-5, seed=1)
    path = write_csv(log, tmp_path / "log.csv")
    doc = calibrate_controller([path], tmp_path / "panda.toml",
                               ControllerCalibConfig(robot="panda", fit=("kp", "kv", "frictionloss", "delay"),
                                                     joints=("joint6", "gripper"), segment_s=1.0, holdout=0),
                               progress=False)
    p = doc["parameters"]
    for f in ("kp", "kv", "frictionloss"):
        assert p[f"joint6.{f}"]["status"] == "identified"
        assert p[f"joint6.{f}"]["value"] == pytest.approx(truth.joints["joint6"][f], rel=0.05)
    for name in ("gripper.kp", "gripper.kv"):  # the fingers never moved
        assert p[name]["status"] == "not identified" and p[name]["value"] == p[name]["nominal"]
        assert "did not excite" in p[name]["note"]
    assert doc["not_identified"] == ["gripper.kp", "gripper.kv"]
    cal = Calibration.load(tmp_path / "panda.toml", nominal.robot)
    assert cal.gripper == Calibration.read(nominal.model, nominal.robot).gripper
    assert doc["holdout_rmse_factor"] is None and doc["arm_rmse"]["holdout"]["after"] is None


def test_errors(short_logs, tmp_path):
    _truth, path = short_logs
    cfg = ControllerCalibConfig(robot="panda", fit=("kp",), joints=("joint2",))
    with pytest.raises(ValueError, match=r"--out .*x\.json: a calibration file is a \.toml"):
        calibrate_controller([path], tmp_path / "x.json", cfg, progress=False)
    with pytest.raises(ValueError, match="--fit: unknown gain"):
        calibrate_controller([path], tmp_path / "x.toml", ControllerCalibConfig(robot="panda", fit=("gain",)),
                             progress=False)
    with pytest.raises(ValueError, match="--joints: no arm joint 'joint8' on panda"):
        calibrate_controller([path], tmp_path / "x.toml", ControllerCalibConfig(robot="panda", joints=("joint8",)),
                             progress=False)
    with pytest.raises(LogError, match="a holdout needs at least 2"):
        calibrate_controller([path], tmp_path / "x.toml", ControllerCalibConfig(robot="panda", segment_s=10),
                             progress=False)
    with pytest.raises(LogError, match=r"cell\.csv: column q_cmd\.joint1: no joint 'joint1' on ur5e"):
        calibrate_controller([path], tmp_path / "x.toml", ControllerCalibConfig(robot="ur5e"), progress=False)
    with pytest.raises(ValueError, match=r"--holdout must be in \[0, 1\)"):
        ControllerCalibConfig(robot="panda", holdout=1.0)
    assert not list(tmp_path.glob("x*"))


def test_cli_and_a_clean_interrupt(short_logs, tmp_path, capsys, monkeypatch):
    _truth, path = short_logs
    out = tmp_path / "cell" / "panda.toml"
    args = ["calibrate", "controller", str(path), "--robot", "panda", "--fit", "kp,delay", "--joints", "joint2",
            "--segment", "1.5", "--out", str(out), "-q"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "joint2.kp" in text and "holdout joint RMSE" in text and fit_json_path(out).exists()
    # Ctrl-C in the middle of the fit: exit 130, nothing written
    out2 = tmp_path / "cell2" / "panda.toml"
    calls = {"n": 0}
    real = DriveFit.predict

    def interrupted(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(DriveFit, "predict", interrupted)
    assert main(args[:-2] + [str(out2), "-q"]) == 130
    assert "interrupted" in capsys.readouterr().err and not out2.exists() and not fit_json_path(out2).exists()


def test_help_says_the_interval_plainly(capsys):
    with pytest.raises(SystemExit):
        main(["calibrate", "controller", "--help"])
    text = capsys.readouterr().out
    assert "95% intervals" in " ".join(text.split()) and "%%" not in text


def test_a_fit_worse_on_the_held_out_log_is_said(nominal, short_logs, tmp_path, capsys):
    """Training segments from the perturbed cell, the held-out one from a nominal cell: the calibrated twin tracks
    the held-out segment worse than the nominal twin, and the terminal says so rather than "0.0x"."""
    _truth, path = short_logs
    traj = design(ExciteConfig(seconds=1.6, rate=500.0, seed=4, joints=("joint2", "joint4")), nominal)
    other = write_csv(record_log(traj, nominal, noise_std=1e-5, seed=3), tmp_path / "nominal_cell.csv")
    assert split_segments(5, 0.2, 0)[1] == [4]  # the held-out segment is the nominal cell's log
    out = tmp_path / "panda.toml"
    assert main(["calibrate", "controller", str(path), str(other), "--robot", "panda", "--fit", "kp,delay",
                 "--joints", "joint2,joint4", "--segment", "1.5", "--holdout", "0.2", "--max-iters", "6",
                 "--out", str(out), "-q"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(fit_json_path(out).read_text())
    assert doc["segments"]["holdout"] == [4] and doc["holdout_rmse_factor"] < 1
    assert "x worse)" in captured.out and "(0.0x)" not in captured.out
    assert "warning: the calibrated twin tracks the held-out segments worse than the nominal one" in captured.err


@pytest.mark.slow
def test_full_recovery_panda_60s_at_500hz(nominal, tmp_path):
    """The issue's figure: a perturbed Panda cell, 60 s of 500 Hz excitation logs; every excited parameter within
    10% and the held-out joint RMSE cut at least 10x."""
    truth = perturbed_calibration(nominal, 11)
    traj = excitation(ExciteConfig(seconds=60.0, rate=500.0, seed=0), nominal)
    log = record_log(traj, cell_scene("panda", calibration=truth), noise_std=2e-5, seed=1)
    path = write_csv(log, tmp_path / "cell.csv")
    doc = calibrate_controller([path], tmp_path / "panda.toml", ControllerCalibConfig(robot="panda"), progress=False)
    base = Calibration.read(nominal.model, nominal.robot)
    checked = 0
    for name, p in doc["parameters"].items():
        if p["status"] == "not identified":
            continue
        joint, _, field = name.partition(".")
        if name == "delay":
            want = truth.delay_s
        elif joint == "gripper":
            want = truth.gripper[field]
        elif field == "kv":  # kv carries kv + damping (damping held nominal)
            want = truth.joints[joint]["kv"] + truth.joints[joint]["damping"] - base.joints[joint]["damping"]
        else:
            want = truth.joints[joint][field]
        assert p["value"] == pytest.approx(want, rel=0.10), name
        checked += 1
    assert checked >= 28 and not [n for n in doc["not_identified"] if n.endswith((".kp", ".kv"))]
    assert doc["holdout_rmse_factor"] >= 10
