"""Rerun recordings (--rrd) of replay, collect and eval, read back from the files they wrote."""

from __future__ import annotations

import io
import json

import numpy as np
from PIL import Image

from dostwins.cli import main

from .conftest import SIZE, episode


def read_rrd(path):
    """{entity path: [(step, value)]} of a recording: scalars as floats, images as decoded arrays, else None."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(str(path)).store().stream():
        rb = chunk.to_record_batch()
        cols = rb.schema.names
        steps = rb.column("step").to_pylist() if "step" in cols else [None] * rb.num_rows
        for i in range(rb.num_rows):
            if "Scalars:scalars" in cols:
                v = rb.column("Scalars:scalars")[i].as_py()[0]
            elif "EncodedImage:blob" in cols:
                v = np.asarray(Image.open(io.BytesIO(bytes(rb.column("EncodedImage:blob")[i].as_py()[0]))))
            else:
                v = None
            out.setdefault(chunk.entity_path, []).append((steps[i], v))
    return {k: sorted(v, key=lambda sv: -1 if sv[0] is None else sv[0]) for k, v in out.items()}


def test_replay_rrd_holds_frames_traces_errors_and_paths(twin_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["replay", str(episode(twin_dataset)), "--out", str(out), "--rrd", "--no-video"]) == 0
    assert str(out / "replay.rrd") in capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())
    n = rep["steps"]
    r = read_rrd(out / "replay.rrd")
    for cam in ("front", "wrist"):
        for side in ("recorded", "twin"):
            frames = r[f"/cameras/{cam}/{side}"]
            assert [s for s, _ in frames] == list(range(n)) and frames[0][1].shape == (SIZE.height, SIZE.width, 3)
    twin = [v for _, v in r["/joints/joint4/twin"]]
    assert twin == [row[3] for row in rep["series"]["joints_twin"]]
    assert [v for _, v in r["/errors/tool_position_mm"]] == [0.0] * n
    assert [v for _, v in r["/errors/psnr_db/front"]] == rep["series"]["psnr"]["front"]
    assert len(r["/action/x"]) == len(r["/state/gripper"]) == n and len(r["/world/ee/arm/twin"]) == n
    assert "/world/ee/arm/recorded/path" in r and "/errors/objects/cube_mm" in r


def test_collect_and_eval_write_one_recording_per_episode(tmp_path, capsys):
    from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
    from dexvla.serve.server import PolicyServer, ServeConfig

    data = tmp_path / "data"
    assert main(["collect", "--task", "pick_cube", "--episodes", "1", "--size", "32", "32", "--out", str(data),
                 "--rrd"]) == 0
    steps = sum(1 for _ in (data / "jsonl" / "ep_000000.jsonl").open())
    r = read_rrd(data / "rrd" / "ep_000000.rrd")
    assert [s for s, _ in r["/cameras/front"]] == list(range(steps + 1))  # every observation, the last one too
    assert len(r["/action/gripper"]) == steps and len(r["/state/z"]) == steps + 1
    assert "/world/ee/arm/path" in r and r["/cameras/wrist"][0][1].shape == (32, 32, 3)
    spec = ScriptedSpec(state_dim=7, horizon=8, rate=0.0, gripper_dims=[6], gripper=1.0, cameras=["front", "wrist"],
                        camera_size=[32, 32], controller="ee_abs")
    server = PolicyServer(ScriptedPolicy(spec), ServeConfig(port=0)).start()
    try:
        assert main(["eval", server.url, "--out", str(tmp_path / "ev"), "--episodes", "2", "--max-steps", "6",
                     "--no-video", "--rrd", str(tmp_path / "rec")]) == 0
    finally:
        server.shutdown()
    capsys.readouterr()
    files = sorted(p.name for p in (tmp_path / "rec").glob("*.rrd"))
    assert files == ["pick_cube_panda_pick_cube_demo_100000.rrd", "pick_cube_panda_pick_cube_demo_100001.rrd"]
    r = read_rrd(tmp_path / "rec" / files[0])
    assert [s for s, _ in r["/cameras/front"]] == list(range(7)) and len(r["/action/x"]) == 6
