"""Replaying twin-recorded episodes in their twin: bit-exact states in both modes, frames as close as the codec
allows, real-robot recordings (no sim key, joint targets), a perturbed twin, and mismatches refused up front."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dostwins.replay.options import ReplayOptions, Thresholds
from dostwins.replay.setup import ReplayMismatch
from dostwins.replay.write import replay_episode

from .conftest import as_real_robot, edit_meta, episode


@pytest.fixture(scope="module")
def actions_report(twin_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("actions")
    return replay_episode(episode(twin_dataset), out, ReplayOptions(mode="actions", html=False)), out


def test_actions_mode_reproduces_the_recorded_states_bit_for_bit(actions_report):
    rep, out = actions_report
    s = rep["sim"]
    assert s["bit_exact"] and s["exact"] == s["compared"] == rep["steps"] > 20 and s["targets_exact"]
    m = rep["motion"]
    assert m["joints"]["max"] == 0.0 and m["ee"][0]["pos_mm"]["max"] == 0.0 and m["ee"][0]["rot_deg"]["max"] == 0.0
    assert m["gripper"][0]["max"] == 0.0 and rep["objects"]["cube"]["pos_mm"]["max"] == 0.0
    assert m["first_exceed"] is None
    assert rep["success"] == {"recorded": True, "replay": True, "replay_step": rep["steps"]}
    assert json.loads((out / "report.json").read_text())["sim"]["bit_exact"] is True


def test_frames_match_up_to_the_video_codec(actions_report):
    rep, _out = actions_report
    for cam, c in rep["visual"]["cameras"].items():
        # 64x48 frames lose ~33 dB to 4:2:0 chroma alone (the floor); the codec costs about a dB more
        assert c["format_floor_psnr"] - 1.5 < c["psnr"]["mean"] <= c["format_floor_psnr"], cam
        assert c["ssim"]["mean"] > 0.9 and len(c["worst_frames"]) == 3
        assert len(rep["series"]["psnr"][cam]) == rep["steps"]


def test_states_mode_puts_the_twin_at_each_recorded_state(twin_dataset, tmp_path):
    rep = replay_episode(episode(twin_dataset), tmp_path, ReplayOptions(mode="states", render=False, html=False))
    assert rep["sim"]["bit_exact"] and rep["motion"]["joints"]["max"] == 0.0
    assert rep["success"]["replay"] is True and rep["visual"] is None
    assert not (tmp_path / "replay.mp4").exists()


def test_a_real_robot_recording_replays_its_joint_targets(joint_dataset, tmp_path):
    real = as_real_robot(joint_dataset, tmp_path / "real")
    cell = tmp_path / "cell.toml"  # the lab's scene: its camera at the recorded size
    cell.write_text((Path(__file__).parents[3] / "assets/scenes/pick_cube.toml").read_text()
                    .replace("size = [224, 224]", "size = [64, 48]"))
    rep = replay_episode(episode(real), tmp_path / "out", ReplayOptions(scene=str(cell), html=False, video=False))
    assert rep["sim"] is None and rep["objects"] is None and rep["twin"]["controller"] == "joint"
    assert rep["success"] == {"recorded": None, "replay": None, "replay_step": None}
    j = rep["motion"]["joints"]
    # the same twin, started at rest where the recording was moving: close, not exact
    assert 0 < j["max"] < 1e-3 and rep["motion"]["first_exceed"] is None
    assert [p["name"] for p in j["per_joint"]] == [f"joint{i}" for i in range(1, 8)]
    assert rep["visual"]["cameras"]["front"]["psnr"]["mean"] > 30
    # the joints in another order, named as the robot model names them: the same replay
    meta = json.loads((real / "meta.json").read_text())
    perm = [6, 0, 1, 2, 3, 4, 5, 7]
    lines = [json.loads(x) for x in episode(real).read_text().splitlines()]
    episode(real).write_text("".join(json.dumps({**x, "action": [x["action"][i] for i in perm]}) + "\n"
                                     for x in lines))
    edit_meta(real, action_names=[f"robot/{meta['action_names'][i]}" if i < 7 else "gripper" for i in perm])
    again = replay_episode(episode(real), tmp_path / "out2", ReplayOptions(scene=str(cell), render=False,
                                                                            html=False))
    assert again["series"]["joints_twin"] == rep["series"]["joints_twin"]


def test_a_perturbed_twin_diverges_and_says_where(twin_dataset, tmp_path):
    cal = tmp_path / "soft.toml"
    cal.write_text('robot = "panda"\ndelay_s = 0.05\n' +
                   "".join(f"[joints.joint{i}]\nkp = 1500.0\nkv = 150.0\n" for i in range(1, 8)))
    rep = replay_episode(episode(twin_dataset), tmp_path / "out",
                         ReplayOptions(calibration=(str(cal),), render=False, html=False,
                                       thresholds=Thresholds(ee_pos_mm=5.0)))
    assert not rep["sim"]["bit_exact"] and rep["sim"]["first_mismatch"] == 1
    fe = rep["motion"]["first_exceed"]
    assert fe["what"] == "tool position (mm)" and fe["value"] > 5.0 and 1 <= fe["step"] < rep["steps"]
    errs = np.asarray(rep["series"]["ee_pos_mm"])[:, 0]
    assert errs[fe["step"]] > 5.0 and (errs[: fe["step"]] <= 5.0).all()
    assert rep["motion"]["joints"]["rmse"] > 1e-3 and rep["twin"]["calibration"] == str(cal)


def test_mismatches_are_refused_naming_the_field(twin_dataset, tmp_path):
    import shutil

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(twin_dataset, dst)
        return dst

    d = copy("robot")
    edit_meta(d, robot="ur5e")
    with pytest.raises(ReplayMismatch, match=r"episodes.jsonl: ep_000000: robot 'panda', but meta.json's robot is "
                                             r"'ur5e'"):
        replay_episode(episode(d), tmp_path / "o1", ReplayOptions(render=False))
    real = as_real_robot(twin_dataset, tmp_path / "real")
    with pytest.raises(ReplayMismatch, match=r"meta.json: robot 'panda': the scene .*aloha_handover.toml holds "
                                             r"'aloha'"):
        replay_episode(episode(real), tmp_path / "o6", ReplayOptions(scene="aloha_handover", render=False))
    with pytest.raises(ReplayMismatch, match=r"meta.json: no twin task or scene recorded: give the cell's scene"):
        replay_episode(episode(real), tmp_path / "o7", ReplayOptions(render=False))
    d = copy("camera")
    meta = json.loads((d / "meta.json").read_text())
    meta["cameras"][1]["name"] = "side"
    edit_meta(d, cameras=meta["cameras"])
    with pytest.raises(ReplayMismatch, match=r"meta.json: cameras\[1\] 'side': no such view"):
        replay_episode(episode(d), tmp_path / "o2", ReplayOptions(render=False))
    d = copy("size")
    meta = json.loads((d / "meta.json").read_text())
    meta["collect"]["image_size"] = None  # recorded at 64x48 with the scene saying 224x224
    edit_meta(d, collect=meta["collect"])
    with pytest.raises(ReplayMismatch, match=r"cameras\[0\] 'front': recorded at 64x48, the twin renders it at "
                                             r"224x224"):
        replay_episode(episode(d), tmp_path / "o3", ReplayOptions(render=False))
    d = copy("names")
    edit_meta(d, action_names=["x", "y", "z", "a", "b", "c", "gripper"])
    with pytest.raises(ReplayMismatch, match=r"action_names .* are not the ee_abs controller's"):
        replay_episode(episode(d), tmp_path / "o4", ReplayOptions(render=False))
    d = copy("video")  # meta.json says 32x32 (and the twin renders that), the videos hold 64x48 frames
    meta = json.loads((d / "meta.json").read_text())
    for c in meta["cameras"]:
        c["height"] = c["width"] = 32
    edit_meta(d, cameras=meta["cameras"], collect={**meta["collect"], "image_size": [32, 32]})
    with pytest.raises(ReplayMismatch, match=r"video/front/ep_000000.mp4: 64x48 frames, meta.json cameras\[0\] "
                                             r"'front' says 32x32"):
        replay_episode(episode(d), tmp_path / "o8", ReplayOptions(render=False))
    with pytest.raises(ReplayMismatch, match=r"scene .*stack_cube|sim\.state has"):
        replay_episode(episode(twin_dataset), tmp_path / "o5", ReplayOptions(scene="stack_cube", render=False))
    for i in range(1, 9):
        assert not (tmp_path / f"o{i}").exists()  # refused before anything was written


def test_recorded_frames_are_undistorted_by_the_cameras_calibration(twin_dataset, actions_report, tmp_path):
    """A scene whose front camera has a lens distortion: the recorded (pinhole) frames are undistorted before the
    comparison, so they no longer match the twin's there; the wrist camera is compared as recorded."""
    text = (Path(__file__).parents[3] / "assets/scenes/pick_cube.toml").read_text()
    lens = tmp_path / "lens.toml"
    lens.write_text(text.replace("size = [224, 224]", "size = [64, 48]\ndistortion = [0.4, 0.0, 0.0, 0.0]"))
    rep = replay_episode(episode(twin_dataset), tmp_path / "out", ReplayOptions(scene=str(lens), video=False,
                                                                                html=False))
    base = actions_report[0]["visual"]["cameras"]
    cams = rep["visual"]["cameras"]
    assert cams["front"]["psnr"]["mean"] < base["front"]["psnr"]["mean"] - 5
    assert cams["wrist"]["psnr"] == base["wrist"]["psnr"] and rep["sim"]["bit_exact"]
