"""``dexvla data init``: a meta.json for a dataset written without one, checked against its episodes."""

from __future__ import annotations

import json

import pytest

from dexvla.cli import main
from dexvla.data.meta import read_meta
from dexvla.data.validate import validate

from .helpers import make_dataset, tree_snapshot

NAMES = "x,y,z,roll,pitch,yaw,gripper"


@pytest.fixture
def bare(tmp_path):
    """Two episodes of two views (64 high, 80 wide), 7-dim state, written as another tool would: no meta.json."""
    root = make_dataset(tmp_path / "ds", episodes=2, length=6, size=(64, 80))
    (root / "meta.json").unlink()
    (root / "jsonl" / "index_cache.json").unlink()
    return root


def run(args, capsys):
    rc = main(["data", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_without_meta_json_validate_warns_and_init_writes_one_from_the_data(bare, capsys):
    rc, out, _ = run(["validate", str(bare)], capsys)
    assert rc == 0 and f"{bare / 'meta.json'}:0: warning: missing: fps (30 assumed)" in out
    assert "`dexvla data init` writes one" in out
    rc, out, err = run(["init", str(bare), "--fps", "15", "--camera", "high", "--camera", "wrist:80x64",
                        "--state-names", NAMES, "--non-delta-dims", "6", "--robot", "arm"], capsys)
    assert rc == 0, err
    assert out.startswith(f"wrote {bare / 'meta.json'}: 15 fps, images_1 high 80x64, images_2 wrist 80x64, state 7 "
                          "dims, action 7 dims (absolute)")
    meta = read_meta(bare)
    assert [(c.name, c.key, c.height, c.width) for c in meta.cameras] == [("high", "images_1", 64, 80),
                                                                         ("wrist", "images_2", 64, 80)]
    assert meta.state_names == NAMES.split(",") and meta.non_delta_dims == [6] and meta.fps == 15
    rep = validate(bare, progress=False)
    assert rep.problems == [] and rep.warnings == []
    rc, out, _ = run(["info", str(bare)], capsys)
    assert "fps         15\n" in out and "meaning     absolute actions" in out


@pytest.mark.parametrize("args,message", [
    (["--camera", "high:64x80", "--camera", "wrist"], "--camera: high: its videos (images_1) are 80x64, not 64x80 "
                                                      "(NAME:WxH is width x height)"),
    (["--camera", "high"], "the episodes hold 2 views (images_1, images_2), --camera names 1"),
    (["--camera", "high", "--camera", "wrist", "--state-names", "x,y"], "--state-names: 2 values, but the "
                                                                        "episodes' states have 7"),
    (["--camera", "high", "--camera", "wrist", "--action-dim", "3"], "--action-dim: 3 values, but the episodes' "
                                                                     "actions have 7"),
    (["--camera", "high:80by64", "--camera", "wrist"], "--camera: expected NAME or NAME:WxH"),
    (["--camera", "high", "--camera", "wrist", "--non-delta-dims", "9"], "non_delta_dims holds 9, outside the "
                                                                         "action's 7 dims"),
])
def test_facts_that_contradict_the_episodes_are_refused_and_nothing_is_written(bare, capsys, args, message):
    before = tree_snapshot(bare)
    rc, out, err = run(["init", str(bare), "--fps", "10", *args], capsys)
    assert rc == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert tree_snapshot(bare) == before


def test_an_existing_meta_json_is_replaced_only_with_force(bare, capsys):
    assert run(["init", str(bare), "--fps", "10", "--camera", "a", "--camera", "b"], capsys)[0] == 0
    first = (bare / "meta.json").read_text()
    rc, _, err = run(["init", str(bare), "--fps", "20", "--camera", "a", "--camera", "b"], capsys)
    assert rc == 2 and f"{bare / 'meta.json'}: exists; pass --force to replace it" in err
    assert (bare / "meta.json").read_text() == first
    rc, _, _ = run(["init", str(bare), "--fps", "20", "--camera", "a", "--camera", "b", "--force",
                    "--action-meaning", "command"], capsys)
    assert rc == 0 and read_meta(bare).fps == 20 and read_meta(bare).action_meaning == "command"


def test_init_before_any_episode_needs_the_sizes_and_the_writer_then_appends(tmp_path, capsys):
    from dexvla.data.reader import DexdataReader
    from dexvla.data.writer import DexdataWriter

    root = tmp_path / "new"
    rc, _, err = run(["init", str(root), "--fps", "50", "--camera", "front"], capsys)
    assert rc == 2 and "--camera: front: give its size as front:WxH" in err and not root.exists()
    rc, _, err = run(["init", str(root), "--fps", "50", "--camera", "front:40x30", "--state-names", "a,b",
                      "--action-names", "va,vb", "--action-meaning", "command"], capsys)
    assert rc == 0, err
    written = json.loads((root / "meta.json").read_text())
    assert written["cameras"] == [{"name": "front", "height": 30, "width": 40, "key": "images_1", "depth": False,
                                   "depth_scale": 1000.0}]
    meta = read_meta(root)
    import numpy as np

    with DexdataWriter(root, meta) as w:  # the writer appends to what init declared
        with w.episode(prompt="go") as ep:
            for t in range(3):
                ep.add_frame(images={"front": np.zeros((30, 40, 3), np.uint8)}, state=[t, 0], action=[1, 2])
    r = DexdataReader(root)
    assert r.num_episodes == 1 and r.meta.action_meaning == "command" and validate(root, progress=False).ok
