"""The issue's figure at a real camera size, and a bimanual robot's recordings: slow (opt in with -m slow)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dexvla.data.imagesize import ImageSize
from dostwins.collect import CollectConfig, collect
from dostwins.replay.options import ReplayOptions
from dostwins.replay.write import replay_episode

from .conftest import as_real_robot, episode

pytestmark = pytest.mark.slow


def test_640x480_replay_is_bit_exact_and_over_40_db(tmp_path):
    data = tmp_path / "big"
    rep = collect(CollectConfig(task="pick_cube", episodes=1, image_size=ImageSize(height=480, width=640)), data,
                  progress=False)
    assert rep.succeeded == 1
    r = replay_episode(episode(data), tmp_path / "out", ReplayOptions(video=False, html=False))
    assert r["sim"]["bit_exact"] and r["success"]["replay"] is True
    for cam, c in r["visual"]["cameras"].items():  # mesh mode against the recorded H.264 (crf 20, yuv420p)
        assert c["psnr"]["mean"] >= 40.0 and c["ssim"]["mean"] > 0.98, (cam, c)


def test_bimanual_recordings_replay_per_arm(tmp_path):
    size = ImageSize(height=48, width=64)
    twin = tmp_path / "twin"
    assert collect(CollectConfig(task="aloha_handover", controller="joint", episodes=1, image_size=size), twin,
                   progress=False).succeeded == 1
    r = replay_episode(episode(twin), tmp_path / "a", ReplayOptions(video=False, html=False))
    assert r["sim"]["bit_exact"] and [e["arm"] for e in r["motion"]["ee"]] == ["left", "right"]
    real = as_real_robot(twin, tmp_path / "real")
    cell = tmp_path / "cell.toml"
    cell.write_text((Path(__file__).parents[3] / "assets/scenes/aloha_handover.toml").read_text()
                    .replace("size = [224, 224]", "size = [64, 48]"))
    r = replay_episode(episode(real), tmp_path / "b", ReplayOptions(scene=str(cell), video=False))
    j = r["motion"]["joints"]
    assert r["twin"]["controller"] == "joint" and len(j["per_joint"]) == 12 and 0 < j["max"] < 0.05
    assert j["per_joint"][0]["name"] == "left/waist" and set(r["visual"]["cameras"]) == {"top", "left_wrist",
                                                                                          "right_wrist"}
