"""Targets of ``dostwins view``: each kind detected, every bad one a one-line error (exit 2) before a server
starts; the episode list sorts."""

from __future__ import annotations

import json

import pytest

from dostwins.cli import main
from dostwins.viewer.sources import EpisodeRow, sort_rows
from dostwins.viewer.targets import detect


def test_kinds(tmp_path, episode_dataset):
    assert detect("pick_cube").kind == "scene" and detect("pick_cube").path.name == "pick_cube.toml"
    assert detect(episode_dataset).kind == "dataset"
    assert detect(episode_dataset / "jsonl" / "ep_000000.jsonl").kind == "episode"
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "eval.json").write_text("{}")
    assert detect(tmp_path / "ev").kind == "eval"
    (tmp_path / "rp").mkdir()
    (tmp_path / "rp" / "report.json").write_text("{}")
    assert detect(tmp_path / "rp").kind == "replay"


@pytest.mark.parametrize("make,says", [
    (lambda p: str(p / "nothing_here"), "no such file, folder or scene"),
    (lambda p: str(p), "a folder without meta.json"),
    (lambda p: (p / "notes.txt").write_text("x") and str(p / "notes.txt"), "not something to view"),
    (lambda p: (p / "loose.jsonl").write_text("{}\n") and str(p / "loose.jsonl"), "not inside a dataset's jsonl/"),
])
def test_bad_targets_are_one_line_errors(tmp_path, capsys, make, says):
    target = make(tmp_path)
    assert main(["view", target, "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and says in err and len(err.splitlines()) == 1, err


def test_policy_needs_a_scene(capsys, episode_dataset):
    assert main(["view", str(episode_dataset), "--port", "0", "--policy", "http://127.0.0.1:9"]) == 2
    assert "live mode runs on a scene" in capsys.readouterr().err


def test_bad_policy_is_one_line(capsys, tmp_path):
    assert main(["view", "pick_cube", "--port", "0", "--policy", str(tmp_path / "no_ckpt")]) == 2
    assert "neither an http(s):// URL nor a checkpoint folder" in capsys.readouterr().err


def test_sorting():
    rows = [EpisodeRow("a", "ep_2", True, "", 7, 30), EpisodeRow("b", "ep_1", False, "horizon reached", 9, 120),
            EpisodeRow("c", "ep_3", None, "unreachable", None, 0)]
    assert [r.name for r in sort_rows(rows, "success")] == ["ep_1", "ep_3", "ep_2"]
    assert [r.name for r in sort_rows(rows, "seed")] == ["ep_2", "ep_1", "ep_3"]
    assert [r.name for r in sort_rows(rows, "steps")] == ["ep_3", "ep_2", "ep_1"]
    assert "FAIL" in rows[1].label() and json.dumps(rows[0].label())
    with pytest.raises(ValueError, match="sort by"):
        sort_rows(rows, "colour")
