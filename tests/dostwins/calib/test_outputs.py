"""Output paths are checked before the work starts: an ``--out`` (``--report``, ``--record``) that cannot be
written is a one-line error with exit status 2, not an OSError reported as a bug after the fit."""

from __future__ import annotations

import pytest

from dostwins.calib.outputs import check_output
from dostwins.cli import main


def test_check_output(tmp_path):
    (tmp_path / "a.csv").write_text("t\n")
    (tmp_path / "d").mkdir()
    assert check_output(tmp_path / "new" / "deeper" / "x.toml", "--out") == tmp_path / "new" / "deeper" / "x.toml"
    assert check_output(tmp_path / "d", "--out", folder=True) == tmp_path / "d"
    with pytest.raises(ValueError, match=r"--out .*a\.csv/x\.toml: .*a\.csv is a file, not a folder"):
        check_output(tmp_path / "a.csv" / "x.toml", "--out")
    with pytest.raises(ValueError, match=r"--report .*a\.csv: a file is there; give a folder"):
        check_output(tmp_path / "a.csv", "--report", folder=True)
    with pytest.raises(ValueError, match=r"--rrd .*d: a folder is there; give a file name"):
        check_output(tmp_path / "d", "--rrd")


def test_every_command_refuses_an_output_under_a_file(tmp_path, capsys):
    blocker = tmp_path / "log.csv"
    blocker.write_text("t\n")
    under = blocker / "sub"
    cases = [
        ["excite", "--robot", "panda", "--seconds", "1", "--out", str(under / "t.csv")],
        ["excite", "--robot", "panda", "--seconds", "1", "--out", str(tmp_path / "t.csv"), "--record",
         str(under / "l.csv")],
        ["board", "--out", str(under / "b.png")],
        ["calibrate", "controller", str(tmp_path / "any.csv"), "--robot", "panda", "--out", str(under / "p.toml")],
        ["calibrate", "controller", str(tmp_path / "any.csv"), "--robot", "panda", "--out", str(tmp_path / "p.toml"),
         "--report", str(blocker)],
        ["calibrate", "camera", str(tmp_path / "pictures"), "--out", str(under / "front.toml")],
        ["calibrate", "appearance", str(tmp_path / "ep.jsonl"), "--scene", "pick_cube", "--out",
         str(under / "a.toml")],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: --") and "\n" not in err and "log.csv" in err and "bug" not in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]  # nothing written


def test_a_camera_calibration_is_a_toml(tmp_path, capsys):
    assert main(["calibrate", "camera", str(tmp_path), "--out", str(tmp_path / "front.png")]) == 2
    assert "a camera calibration file is a .toml" in capsys.readouterr().err
