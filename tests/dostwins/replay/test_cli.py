"""`dostwins replay` on the command line: one episode (report.json, report.html, replay.mp4, the summary), a dataset
with workers and a broken episode, and bad input as one-line errors with exit status 2."""

from __future__ import annotations

import json
import re
import shutil

from dexvla.data.video import VideoDecoder
from dostwins.cli import main

from .conftest import SIZE, episode


def test_one_episode_writes_report_page_and_video(twin_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["replay", str(episode(twin_dataset)), "--out", str(out), "--worst-frames", "2"]) == 0
    text = capsys.readouterr().out
    assert "sim state: bit-exact" in text and "first step over a threshold: none" in text
    assert re.search(r"front\s+\d\d\.\d\d\s+\d\d\.\d\d\s+0\.9\d+", text)
    rep = json.loads((out / "report.json").read_text())
    n = rep["steps"]
    page = (out / "report.html").read_text()
    # self-contained: inline SVG plots and embedded frames, nothing fetched
    assert page.count("<svg") >= 7 + 2 + 4 and page.count("<img src='data:image/png;base64,") == 2 * 2
    assert "src='http" not in page and "<script" not in page and "sim state bit-exact" in page
    dec = VideoDecoder(out / "replay.mp4")
    try:  # one frame per step: a row per camera of recorded | twin | difference
        assert len(dec) == n and (dec.width, dec.height) == (3 * SIZE.width, 2 * SIZE.height)
        frame = dec.get(n // 2)
    finally:
        dec.close()
    rec, twin, diff = (frame[: SIZE.height, i * SIZE.width: (i + 1) * SIZE.width].astype(int) for i in range(3))
    assert abs(rec - twin).mean() < 6 and rec.std() > 10 and diff.mean() < abs(rec - twin).mean() * 8 + 8


def _dataset_of_three(src, dst):
    """The episode, a copy of it under another name, and a broken one (a line without the sim key)."""
    shutil.copytree(src, dst)
    (dst / "jsonl" / "index_cache.json").unlink()
    ep = episode(dst)
    lines = ep.read_text().splitlines()
    (dst / "jsonl" / "ep_000001.jsonl").write_text("\n".join(lines) + "\n")
    bad = [json.loads(x) for x in lines]
    del bad[1]["sim"]
    (dst / "jsonl" / "ep_000002.jsonl").write_text("".join(json.dumps(x) + "\n" for x in bad))
    rec = json.loads((dst / "episodes.jsonl").read_text().splitlines()[0])
    with open(dst / "episodes.jsonl", "a") as f:
        for name in ("ep_000001", "ep_000002"):
            f.write(json.dumps({**rec, "episode": name}) + "\n")
    return dst


def test_a_dataset_is_replayed_with_workers_and_a_summary(twin_dataset, tmp_path, capsys):
    data = _dataset_of_three(twin_dataset, tmp_path / "data")
    out = tmp_path / "out"
    code = main(["replay", str(data), "--out", str(out), "--workers", "2", "--no-render", "--mode", "states"])
    text = capsys.readouterr().out
    assert code == 4  # one episode could not be replayed: listed, the others reported
    assert re.search(r"ep_000000\s+\d+\s+exact", text) and re.search(r"ep_000001\s+\d+\s+exact", text)
    assert re.search(r"not replayed: ep_000002: .*ep_000002.jsonl:2: has a 'sim' key on some lines only", text)
    summary = json.loads((out / "summary.json").read_text())
    assert [r["episode"] for r in summary["episodes"]] == ["ep_000000", "ep_000001"]
    assert summary["overall"]["bit_exact"] == 2 and len(summary["failed"]) == 1
    assert (out / "ep_000001" / "report.json").exists() and not (out / "ep_000002").exists()
    index = (out / "index.html").read_text()
    assert "href='ep_000000/report.html'" in index and "ep_000002" in index


def test_bad_input_is_one_line_and_exit_2(twin_dataset, tmp_path, capsys):
    cases = [
        (["replay", str(tmp_path / "nope.jsonl"), "--out", str(tmp_path / "o")], r"nope.jsonl: no such episode file"),
        (["replay", str(twin_dataset / "meta.json"), "--out", str(tmp_path / "o")], r"not an episode file"),
        (["replay", str(episode(twin_dataset)), "--out", str(tmp_path / "o"), "--scene", "nowhere"],
         r"nowhere: no such scene"),
        (["replay", str(episode(twin_dataset)), "--out", str(tmp_path / "o"), "--calibration",
          str(twin_dataset / "meta.json")], r"meta.json: not valid TOML"),
        (["replay", str(episode(twin_dataset)), "--out", str(tmp_path / "o"), "--joint-threshold", "0"],
         r"threshold joint_rad must be > 0"),
        (["replay", str(twin_dataset), "--out", str(tmp_path / "o"), "--rrd", "x.rrd"], r"--rrd: a dataset's"),
        # outputs that cannot be written: refused before the replay, not an OSError reported as a bug
        (["replay", str(episode(twin_dataset)), "--out", str(twin_dataset / "meta.json")],
         r"--out .*meta\.json: a file is there; give a folder"),
        (["replay", str(twin_dataset), "--out", str(twin_dataset / "meta.json" / "o")],
         r"--out .*meta\.json is a file, not a folder"),
        (["replay", str(episode(twin_dataset)), "--out", str(tmp_path / "o"), "--rrd", str(tmp_path)],
         r"--rrd .*: a folder is there; give a file name"),
    ]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and re.search(msg, err), (argv, err)
    assert not (tmp_path / "o").exists()
