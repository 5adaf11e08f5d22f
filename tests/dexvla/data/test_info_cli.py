"""`dexvla data info`, the command-line surface (help, errors without tracebacks) and the demo."""

from __future__ import annotations

import json
import subprocess
import sys

from dexvla.cli import main
from dexvla.data.info import dataset_info

from .helpers import make_dataset


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dexvla", *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd)


def test_info_reports_the_dataset(tmp_path, capsys):
    root = make_dataset(tmp_path / "ds", episodes=3, length=10, size=(32, 48), depth=True)
    info = dataset_info(root)
    assert (info["episodes"], info["frames"], info["fps"], info["duration_s"]) == (3, 30, 10.0, 3.0)
    assert [(c["name"], c["resolution"], c["depth"]) for c in info["cameras"]] == [
        ("cam_high", "48x32", True), ("cam_wrist", "48x32", False)]
    assert (info["state_dim"], info["action_dim"], info["non_delta_dims"]) == (7, 7, [6])
    assert info["action_source"] == {"next_state": 3}
    assert info["bytes"]["video"] > 0 and info["bytes"]["jsonl"] > 0
    assert main(["data", "info", str(root)]) == 0
    out = capsys.readouterr().out
    for text in ("episodes    3", "frames      30", "48x32  + depth", "duration", "size"):
        assert text in out
    assert main(["data", "info", str(root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 30


def test_help_and_errors_without_tracebacks(tmp_path):
    res = run("--help")
    assert res.returncode == 0 and "data" in res.stdout
    res = run("data", "--help")
    for cmd in ("info", "validate", "stats", "convert", "generate", "demo"):
        assert cmd in res.stdout
    res = run("data", "info", str(tmp_path / "missing"))
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "Traceback" not in res.stderr
    assert "no such dataset folder" in res.stderr
    res = run("data", "stats", str(tmp_path), "--horizon", "0")
    assert res.returncode == 2 and "--horizon: must be >= 1" in res.stderr
    res = subprocess.run([sys.executable, "-m", "dostwins", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "dostwins" in res.stdout


def test_generate_then_validate(tmp_path):
    res = run("data", "generate", str(tmp_path / "g"), "--episodes", "2", "--length", "6", "--size", "32", "32",
              "--depth", "--codec", "av1", "--gop", "3")
    assert res.returncode == 0, res.stderr
    res = run("data", "validate", str(tmp_path / "g"))
    assert res.returncode == 0 and "OK (2 episodes, 12 frames, 6 videos checked)" in res.stderr


def test_demo_runs_end_to_end(tmp_path):
    res = run("data", "demo", "--out", str(tmp_path / "demo"), "--episodes", "3", "--length", "20", "--size",
              "48", "48")
    assert res.returncode == 0, res.stderr
    for text in ("== 2. validate", "OK: 3 episodes, 60 frames", "wrote", "samples/s", "max error"):
        assert text in res.stdout
    err = float(res.stdout.split("max error ")[1].split()[0])
    assert err < 1e-4
    res = run("data", "demo", "--out", str(tmp_path / "demo"), "--episodes", "2", "--length", "10")
    assert res.returncode == 0  # re-running replaces its own dataset
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "precious.txt").write_text("keep me")
    res = run("data", "demo", "--out", str(tmp_path / "other"))
    assert res.returncode == 2 and "not a demo dataset" in res.stderr
    assert (tmp_path / "other" / "precious.txt").read_text() == "keep me"


def test_bad_arguments_are_named(tmp_path, capsys):
    assert main(["data", "convert", str(tmp_path), str(tmp_path / "d"), "--episodes", "a,b"]) == 2
    assert "--episodes: expected comma-separated episode indices" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["data", "demo", "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_generate_takes_the_size_as_width_then_height(tmp_path, capsys):
    """--size W H, as in every command (dostwins collect and render too): --size 48 32 is 48 wide, 32 high."""
    assert main(["data", "generate", str(tmp_path / "g"), "--episodes", "1", "--length", "2", "--size", "48",
                 "32"]) == 0
    assert [c["resolution"] for c in dataset_info(tmp_path / "g")["cameras"]] == ["48x32", "48x32"]
    assert main(["data", "generate", str(tmp_path / "h"), "--size", "48", "0"]) == 2
    assert capsys.readouterr().err == "error: --size: expected a width and height of at least 1 pixel, got 48 0\n"
    res = run("data", "generate", "--help")
    assert "--size W H" in res.stdout and "640x480" in res.stdout
