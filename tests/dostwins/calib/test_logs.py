"""Joint logs in every format calibration accepts, and one-line errors naming the file, column and row for
everything that does not fit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dexvla.data.meta import DatasetMeta, write_meta
from dostwins.calib.cell import cell_scene
from dostwins.calib.logs import (GAP_FACTOR, JointLog, LogError, controller_names, read_log, read_logs, to_columns,
                                 write_csv, write_npz)
from dostwins.robots.registry import get_robot

PANDA = get_robot("panda")
JOINTS = [f"joint{i}" for i in range(1, 8)]


def make_log(rows: int = 50, rate: float = 500.0, gripper: bool = True, velocities: bool = True) -> JointLog:
    rng = np.random.default_rng(0)
    t = 1.5 + np.arange(rows) / rate
    n = 8 if gripper else 7
    names = JOINTS + (["gripper"] if gripper else [])
    return JointLog(t, rng.normal(size=(rows, n)), rng.normal(size=(rows, n)), names, "mem", 7,
                    rng.normal(size=(rows, 7)) if velocities else None, {"tau": rng.normal(size=(rows, 7))})


def write_columns_csv(path, cols: dict[str, np.ndarray]) -> None:
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(repr(float(v)) for v in row)
                                                      for row in np.stack(list(cols.values()), axis=1)) + "\n")


@pytest.mark.parametrize("writer", [write_csv, write_npz])
def test_csv_and_npz_round_trip_bit_exact(tmp_path, writer):
    log = make_log()
    path = writer(log, tmp_path / ("log.csv" if writer is write_csv else "log.npz"))
    (back,) = read_log(path, PANDA)
    assert back.names == log.names and back.n_arm == 7 and back.has_gripper
    for a, b in ((back.t, log.t), (back.q_cmd, log.q_cmd), (back.q_meas, log.q_meas), (back.qd_meas, log.qd_meas),
                 (back.extras["tau"], log.extras["tau"])):
        np.testing.assert_array_equal(a, b)
    assert abs(back.dt - 1 / 500) < 1e-12


def test_columns_in_any_order_by_controller_names_and_without_gripper(tmp_path):
    aloha = get_robot("aloha")
    names = [j for a in aloha.arms for j in a.joints]
    short = [n for n in controller_names(aloha) if not n.endswith("gripper")]  # left/waist ...
    assert short[0] == "left/waist" and names[0] == "vx300s_left/waist"
    rng = np.random.default_rng(1)
    cols = {f"q_meas.{n}": rng.normal(size=20) for n in reversed(short)}
    cols["t"] = np.arange(20) * 0.01
    cols.update({f"q_cmd.{n}": rng.normal(size=20) for n in names})
    write_columns_csv(tmp_path / "a.csv", cols)
    (log,) = read_log(tmp_path / "a.csv", aloha)
    assert log.names == names and not log.has_gripper and log.qd_meas is None
    np.testing.assert_array_equal(log.q_meas[:, 0], cols["q_meas.left/waist"])


def _csv(tmp_path, text: str):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    return p


HEADER = "t," + ",".join(f"q_cmd.{j}" for j in JOINTS) + "," + ",".join(f"q_meas.{j}" for j in JOINTS)


def _rows(times, bad: dict | None = None) -> str:
    lines = []
    for i, t in enumerate(times):
        vals = [str(t)] + ["0.1"] * 14
        for (r, c), v in (bad or {}).items():
            if r == i:
                vals[c] = v
        lines.append(",".join(vals))
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("text, message", [
    ("", "bad.csv: empty file"),
    (HEADER.replace("q_cmd.joint3", "q_cmd.joint9") + "\n" + _rows([0, 0.01, 0.02]),
     "bad.csv: column q_cmd.joint9: no joint 'joint9' on panda (joints: joint1,"),
    (HEADER.replace(",q_meas.joint5", "") + "\n" + "\n".join(",".join(["0.1"] * 14) for _ in range(3)) + "\n",
     "bad.csv: missing column q_meas.joint5 (a log needs t, q_cmd.<joint> and q_meas.<joint> for every arm joint"),
    (HEADER.replace("t,", "time,", 1) + "\n" + _rows([0, 0.01, 0.02]), "bad.csv: missing column 't' (seconds)"),
    (HEADER + "\n" + _rows([0, 0.01, 0.01, 0.02]), "bad.csv: row 3: column t: time 0.01 does not increase"),
    (HEADER + "\n" + _rows([0, 0.01, 0.02, 0.2, 0.21]), "bad.csv: row 4: column t: a gap of 0.18 s after t=0.02"),
    (HEADER + "\n" + _rows([0, 0.01, 0.02], {(1, 9): "nan"}), "bad.csv: row 2: column q_meas.joint2: nan (NaN"),
    (HEADER + "\n" + _rows([0, 0.01, 0.02], {(2, 3): "abc"}), "bad.csv: row 3: column q_cmd.joint3: 'abc' is not a"),
    (HEADER + "\n" + _rows([0, 0.01, 0.02]) + "0.03,1\n", "bad.csv: row 4: 2 values, the header names 15 columns"),
    (HEADER + ",q_cmd.joint1\n" + _rows([0, 0.01]), "bad.csv: column q_cmd.joint1 appears twice"),
    (HEADER + ",q_cmd.gripper\n" + "\n".join(_rows([0, 0.01, 0.02]).strip().split("\n")[i] + ",1" for i in range(3)),
     "bad.csv: missing column q_meas.gripper (a gripper needs both"),
    (HEADER + ",qd_meas.joint1\n" + "\n".join(_rows([0, 0.01, 0.02]).strip().split("\n")[i] + ",1" for i in range(3)),
     "bad.csv: missing column qd_meas.joint2 (velocities are all arm joints' or none)"),
    (HEADER + "\n" + _rows([0, 0.01]), "bad.csv: 2 rows; a log needs at least 3"),
])
def test_csv_errors_name_file_column_and_row(tmp_path, text, message):
    with pytest.raises(LogError) as e:
        read_log(_csv(tmp_path, text), PANDA)
    assert str(e.value).startswith(str(tmp_path / message.split(":")[0])) and message.split(": ", 1)[1] in str(e.value)
    assert "\n" not in str(e.value)


def test_gap_threshold_is_relative_to_the_median_step(tmp_path):
    ok = [0, 0.01, 0.02, 0.02 + 0.0099 * GAP_FACTOR, 0.06 + 0.0099 * GAP_FACTOR]
    read_log(_csv(tmp_path, HEADER + "\n" + _rows(ok)), PANDA)  # 2.97 median steps: not a gap


def test_npz_errors(tmp_path):
    cols = to_columns(make_log(rows=10))
    p = tmp_path / "x.npz"
    np.savez(p, **{**cols, "q_meas.joint4": np.array([object()] * 10, dtype=object)})
    with pytest.raises(LogError, match=r"x\.npz: not a plain \.npz of numeric columns"):
        read_log(p, PANDA)  # nothing is unpickled
    bad = dict(cols)
    bad["q_cmd.joint2"] = bad["q_cmd.joint2"].copy()
    bad["q_cmd.joint2"][6] = np.inf
    np.savez(p, **bad)
    with pytest.raises(LogError, match=r"x\.npz: row 7: column q_cmd\.joint2: inf"):
        read_log(p, PANDA)
    np.savez(p, **{k: v for k, v in cols.items() if k != "q_cmd.joint7"})
    with pytest.raises(LogError, match=r"x\.npz: missing column q_cmd\.joint7"):
        read_log(p, PANDA)
    np.savez(p, **{**cols, "q_cmd.joint1": cols["q_cmd.joint1"][:5]})
    with pytest.raises(LogError, match=r"x\.npz: column q_cmd\.joint1: \(5,\) values, expected 10"):
        read_log(p, PANDA)
    np.savez(p, **{**cols, "label": np.array(["a"] * 10)})
    with pytest.raises(LogError, match=r"x\.npz: column label: dtype <U1, expected numbers"):
        read_log(p, PANDA)
    (tmp_path / "y.npz").write_bytes(b"not a zip")
    with pytest.raises(LogError, match=r"y\.npz: not a"):
        read_log(tmp_path / "y.npz", PANDA)
    with pytest.raises(FileNotFoundError, match="no such log"):
        read_log(tmp_path / "none.csv", PANDA)
    with pytest.raises(LogError, match=r"z\.txt: not a log"):
        (tmp_path / "z.txt").write_text("x")
        read_log(tmp_path / "z.txt", PANDA)


# ---------------------------------------------------------------------------------------------- Dexdata
def joint_dataset(root, log: JointLog, fps: float = 10.0, signals: bool = False, lines: list[dict] | None = None):
    """A Dexdata dataset as a real robot would record it with the joint controller (no sim key)."""
    names = controller_names(PANDA)
    extra = {"log_signals": {"qd_meas": JOINTS}} if signals else {}
    root.mkdir(parents=True, exist_ok=True)
    write_meta(root, DatasetMeta(fps=fps, cameras=[], robot="panda", state_names=names, action_names=names,
                                 extra=extra))
    (root / "jsonl").mkdir(parents=True, exist_ok=True)
    rows = lines if lines is not None else [
        {"state": log.q_meas[i].tolist(), "action": log.q_cmd[i].tolist(), "prompt": "",
         **({"qd_meas": log.qd_meas[i].tolist()} if signals else {})} for i in range(len(log))]
    for ep in ("ep_000000", "ep_000001"):
        (root / "jsonl" / f"{ep}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return root / "jsonl" / "ep_000001.jsonl"


def test_dexdata_joint_episodes_any_fps_with_extras(tmp_path):
    log = make_log(rows=30)
    ep = joint_dataset(tmp_path / "ds", log, fps=10.0, signals=True)
    logs = read_log(tmp_path / "ds", PANDA)  # the dataset folder: every episode
    assert len(logs) == 2 and logs[1].source == str(ep)
    (one,) = read_log(ep, PANDA)  # one episode's jsonl finds meta.json above jsonl/
    np.testing.assert_allclose(one.t, np.arange(30) / 10.0)
    np.testing.assert_array_equal(one.q_meas, log.q_meas)
    np.testing.assert_array_equal(one.q_cmd, log.q_cmd)
    np.testing.assert_array_equal(one.qd_meas, log.qd_meas)
    assert one.names == JOINTS + ["gripper"] and len(read_logs([ep, tmp_path / "ds"], PANDA)) == 3


def test_dexdata_errors(tmp_path):
    log = make_log(rows=5)
    ep = joint_dataset(tmp_path / "a", log)
    lines = ep.read_text().splitlines()
    bad = json.loads(lines[2])
    bad["state"][3] = "x"
    ep.write_text("\n".join(lines[:2] + [json.dumps(bad)] + lines[3:]) + "\n")
    with pytest.raises(LogError, match=r"ep_000001\.jsonl:3: state holds something that is not a number"):
        read_log(ep, PANDA)
    bad["state"] = bad["state"][:3]
    ep.write_text("\n".join(lines[:2] + [json.dumps(bad)] + lines[3:]) + "\n")
    with pytest.raises(LogError, match=r"ep_000001\.jsonl:3: state must be a list of 8 numbers"):
        read_log(ep, PANDA)
    # an end-effector dataset without sim lines: nothing to read joints from
    (tmp_path / "b").mkdir()
    write_meta(tmp_path / "b", DatasetMeta(fps=10, cameras=[], robot="panda", state_names=list("xyzrpwg"),
                                           action_names=list("xyzrpwg")))
    (tmp_path / "b" / "jsonl").mkdir(exist_ok=True)
    (tmp_path / "b" / "jsonl" / "e.jsonl").write_text(json.dumps({"state": [0] * 7, "action": [0] * 7}) + "\n")
    with pytest.raises(LogError, match=r"e\.jsonl: states/actions are not joint positions of panda .* no sim key"):
        read_log(tmp_path / "b", PANDA)
    with pytest.raises(LogError, match=r"meta\.json: robot: the dataset's robot is 'panda', not 'ur5e'"):
        read_log(tmp_path / "b", get_robot("ur5e"))
    (tmp_path / "c").mkdir()
    with pytest.raises(LogError, match=r"c: not a Dexdata dataset \(no meta\.json\)"):
        read_log(tmp_path / "c", PANDA)
    (tmp_path / "c" / "e.jsonl").write_text("{}\n")
    with pytest.raises(LogError, match=r"no meta\.json at"):
        read_log(tmp_path / "c" / "e.jsonl", PANDA)
    nan_log = make_log(rows=5)
    nan_log.q_meas[3, 1] = np.nan
    rows = [{"state": [None if np.isnan(v) else v for v in nan_log.q_meas[i]], "action": nan_log.q_cmd[i].tolist()}
            for i in range(5)]
    ep = joint_dataset(tmp_path / "d", nan_log, lines=rows)
    with pytest.raises(LogError, match=r"ep_000001\.jsonl: line 4: column state/action joint2: nan"):
        read_log(ep, PANDA)


@pytest.fixture(scope="module")
def twin_episode(tmp_path_factory):
    """One pick_cube episode the twin recorded with end-effector control and sim lines (as `dostwins collect`)."""
    from dostwins.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("twin") / "ds"
    rep = collect(CollectConfig(task="pick_cube", controller="ee_abs", episodes=1, views=("front",),
                                image_size=ImageSize(height=16, width=16)), out, workers=1, progress=False)
    assert rep.succeeded == 1, rep.failures
    return out


def test_twin_episodes_are_read_from_their_sim_key(twin_episode):
    scene = cell_scene("panda", "pick_cube")
    (log,) = read_log(twin_episode, PANDA, scene.binding)
    lines = [json.loads(x) for x in (twin_episode / "jsonl" / "ep_000000.jsonl").read_text().splitlines()]
    b = scene.binding
    assert len(log) == len(lines) and log.names == JOINTS + ["gripper"]
    np.testing.assert_array_equal(log.t, [x["sim"]["t"] for x in lines])
    np.testing.assert_array_equal(log.q_meas[:, :7], [np.asarray(x["sim"]["qpos"])[b.arms[0].qpos] for x in lines])
    np.testing.assert_array_equal(log.q_cmd[:, :7], [x["sim"]["target"][:7] for x in lines])
    np.testing.assert_array_equal(log.qd_meas, [np.asarray(x["sim"]["qvel"])[b.arms[0].dof] for x in lines])
    # gripper: the command (ctrl 0..255 -> 0..1) and the opening measured from the fingers, as the state says
    np.testing.assert_allclose(log.q_cmd[:, 7], [x["action"][6] for x in lines], atol=1e-6)
    np.testing.assert_allclose(log.q_meas[:, 7], [x["state"][6] for x in lines], atol=1e-6)
    with pytest.raises(LogError, match=r"sim\.qpos has 16 values, the scene's model 9: pass the scene the episode "
                                       r"was recorded in"):
        read_log(twin_episode, PANDA, cell_scene("panda").binding)
    with pytest.raises(LogError, match="reading its sim key needs the scene"):
        read_log(twin_episode, PANDA)


def test_a_twin_recording_with_objects_replays_exactly_from_its_sim_state(twin_episode, tmp_path):
    """Segments of a twin-recorded episode start from its whole recorded physics state (the cube where it was,
    in the gripper or not), so the nominal twin reproduces its own recording; started with the objects at the
    scene's layout the grasp differs and the joints are off by ~1e-3 rad before any fit."""
    from dostwins.calib.controller import ControllerCalibConfig, calibrate_controller

    (log,) = read_log(twin_episode, PANDA, cell_scene("panda", "pick_cube").binding)
    assert log.sim_qpos is not None and log.sim_qpos.shape[0] == len(log)
    cfg = ControllerCalibConfig(robot="panda", scene="pick_cube", fit=("kp",), joints=("joint2",), max_iters=1,
                                segment_s=2.0, holdout=0.0)
    doc = calibrate_controller([twin_episode], tmp_path / "panda.toml", cfg, progress=False)
    assert max(doc["rmse"]["train"]["before"].values()) < 1e-9, doc["rmse"]["train"]["before"]
