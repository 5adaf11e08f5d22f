"""RLDS (TFRecord shards as TensorFlow Datasets writes them) -> Dexdata (dexvla.data.convert.rlds).

The datasets are written by tests/dexvla/data/rlds_tfrecord.py, which encodes the TFRecord framing, the
protobuf messages and features.json on its own (no code shared with the reader).
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from dexvla.cli import main
from dexvla.data.convert.rlds import convert_rlds
from dexvla.data.convert.tf_example import parse_record
from dexvla.data.convert.tfrecord import crc32c, masked_crc32c, read_records
from dexvla.data.errors import DexdataError
from dexvla.data.meta import VideoSettings
from dexvla.data.reader import DexdataReader
from dexvla.data.synthetic import synthetic_episode
from dexvla.data.validate import validate

from . import rlds_tfrecord as rt
from .lerobot_v3 import encode_png

SIZE = (32, 48)  # height, width
LOSSLESS = VideoSettings(codec="h264-lossless")  # so frames compare exactly with the images written
TRAIN = [[3, 4], [5]]  # steps per episode, per shard
VAL = [[4]]
STEPS = {
    "observation/image": rt.image(*SIZE, "jpeg"),
    "observation/wrist_image": rt.image(*SIZE, "png"),
    "observation/state": rt.tensor("float32", (7,)),
    "observation/language_embedding": rt.tensor("float32", (4,)),
    "action": rt.tensor("float32", (7,)),
    "reward": rt.tensor("float32"),
    "discount": rt.tensor("float32"),
    "is_first": rt.tensor("bool"),
    "is_last": rt.tensor("bool"),
    "is_terminal": rt.tensor("bool"),
    "language_instruction": rt.text(),
}
EPISODE = {"episode_metadata/file_path": rt.text()}


def make_steps(e: int, n: int) -> list[dict]:
    """Episode ``e``: synthetic views (cam_high as JPEG, cam_wrist as PNG), its state, an action near the next."""
    frames = list(synthetic_episode(np.random.default_rng([9, e]), n, SIZE))
    steps = []
    for t, fr in enumerate(frames):
        nxt = frames[min(t + 1, n - 1)]["state"]
        steps.append({
            "observation/image": rt.encode_jpeg(fr["images"]["cam_high"]),
            "observation/wrist_image": encode_png(fr["images"]["cam_wrist"]),
            "observation/state": fr["state"],
            "observation/language_embedding": np.full(4, e + t / 10, dtype=np.float32),
            "action": (nxt + np.float32(1 / 3)).astype(np.float32),
            "reward": np.float32(t == n - 1), "discount": np.float32(1 - t / 7),
            "is_first": t == 0, "is_last": t == n - 1, "is_terminal": t == n - 1,
            "language_instruction": f"task {e}: put the cube on the mark",
            "_wrist": fr["images"]["cam_wrist"],  # the raw pixels (not written)
        })
    return steps


def make_splits(layout: dict[str, list[list[int]]]) -> tuple[dict, list[list[dict]]]:
    """{split: [shard: [n_steps]]} -> the step dicts to write, and every episode in order."""
    splits, order, e = {}, [], 0
    for split, shards in layout.items():
        splits[split] = []
        for shard in shards:
            eps = []
            for n in shard:
                eps.append(make_steps(e, n))
                order.append(eps[-1])
                e += 1
            splits[split].append(eps)
    return splits, order


def write_toy(root: Path, sequence: bool = False, layout: dict | None = None) -> tuple[Path, list[list[dict]]]:
    splits, order = make_splits(layout or {"train": TRAIN, "val": VAL})
    values = [{"episode_metadata/file_path": f"/raw/episode_{i}.h5"} for i in range(len(order))]
    rt.write_rlds(root, splits, STEPS, EPISODE, values, sequence=sequence)
    return root, order


def assert_episode(reader: DexdataReader, e: int, steps: list[dict]) -> None:
    table = reader.table(e)
    want_state = np.stack([s["observation/state"] for s in steps]).astype(np.float32)
    want_action = np.stack([s["action"] for s in steps]).astype(np.float32)
    np.testing.assert_array_equal(table.state.view(np.uint32), want_state.view(np.uint32))  # bit-exact
    np.testing.assert_array_equal(table.action.view(np.uint32), want_action.view(np.uint32))
    assert table.action_stored
    assert table.prompts == [s["language_instruction"] for s in steps]
    n = len(steps)
    high = reader.frames(e, reader.meta.camera("image").key, list(range(n)))
    wrist = reader.frames(e, reader.meta.camera("wrist_image").key, list(range(n)))
    for t, s in enumerate(steps):
        assert np.array_equal(high[t], rt.decode_image(s["observation/image"])), t  # the JPEG as decoded
        assert np.array_equal(wrist[t], s["_wrist"]), t  # the PNG's pixels
        line = table.line(t)
        assert np.float32(line["reward"]) == s["reward"] and np.float32(line["discount"]) == s["discount"]
        assert line["is_terminal"] is bool(s["is_terminal"])
        assert "is_first" not in line and "observation.language_embedding" not in line


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> tuple[Path, list[list[dict]]]:
    return write_toy(tmp_path_factory.mktemp("rlds") / "toy_dataset" / "1.0.0")


@pytest.fixture(scope="module")
def converted(toy, tmp_path_factory):
    root, _order = toy
    out = tmp_path_factory.mktemp("dexdata") / "out"
    return convert_rlds(root.parent, out, video=LOSSLESS, progress=False), out


@pytest.fixture
def toy_copy(toy, tmp_path) -> Path:
    root, _ = toy
    shutil.copytree(root, tmp_path / "toy")
    return tmp_path / "toy"


def shard(root: Path, split: str = "train", i: int = 0, n: int = 2) -> Path:
    return root / f"toy_dataset-{split}.tfrecord-{i:05d}-of-{n:05d}"


# ---------------------------------------------------------------------------------------------- the formats

@pytest.mark.parametrize("n", [0, 1, 9, 4095, 4096, 4097, 70_001, 300_007])
def test_crc32c_matches_a_bitwise_table(n):
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    assert crc32c(data) == rt.crc32c(data)  # the long inputs take the blocked numpy path
    assert masked_crc32c(data) == rt.masked(data)


def test_crc32c_check_value():
    assert crc32c(b"123456789") == rt.crc32c(b"123456789") == 0xE3069283  # CRC-32C's published check value


def test_example_wire_format_every_encoding():
    ints = [0, 1, -1, 127, 128, 2**40, -(2**63), 2**63 - 1]
    msg = rt.example({"b": rt.bytes_feature([b"", b"\x00\xff", "é".encode()]),
                      "fp": rt.float_feature([0.5, -2.25, 1e30]), "fu": rt.float_feature([3.5, 1 / 3], packed=False),
                      "ip": rt.int64_feature(ints), "iu": rt.int64_feature(ints, packed=False), "empty": b""})
    feats, lists = parse_record(msg)
    assert lists is None
    assert feats["b"].kind == "bytes" and feats["b"].values == [b"", b"\x00\xff", "é".encode()]
    np.testing.assert_array_equal(feats["fp"].values, np.float32([0.5, -2.25, 1e30]))
    np.testing.assert_array_equal(feats["fu"].values, np.float32([3.5, 1 / 3]))
    for k in ("ip", "iu"):
        assert feats[k].kind == "int64" and feats[k].values.tolist() == ints
    assert feats["empty"].kind is None and len(feats["empty"]) == 0
    ctx, lists = parse_record(rt.sequence_example({"c": rt.int64_feature([7])},
                                                  {"steps/x": [rt.float_feature([1, 2]), rt.float_feature([3, 4])]}))
    assert ctx["c"].values.tolist() == [7]
    assert [f.values.tolist() for f in lists["steps/x"]] == [[1, 2], [3, 4]]


def test_records_are_read_back(tmp_path):
    path = tmp_path / "x.tfrecord"
    blobs = [b"", b"a", os.urandom(5000)]
    path.write_bytes(b"".join(rt.frame(b) for b in blobs))
    assert list(read_records(path)) == blobs


# ---------------------------------------------------------------------------------------------- conversion

def test_converts_the_train_split(toy, converted):
    _root, order = toy
    rep, out = converted
    assert (rep.episodes, rep.frames) == (3, 12)
    assert rep.name == "toy_dataset" and rep.split == "train"
    assert rep.cameras == {"image": "observation/image", "wrist_image": "observation/wrist_image"}
    assert rep.state == ["observation/state"] and rep.action == ["action"] and rep.prompt == "language_instruction"
    assert sorted(rep.extras) == ["discount", "is_terminal", "reward"]
    assert any(s.startswith("observation/language_embedding [4]") for s in rep.skipped)
    reader = DexdataReader(out)
    assert [e.frames for e in reader.episodes] == [3, 4, 5]
    meta = reader.meta
    assert meta.fps == 10 and [(c.name, c.height, c.width) for c in meta.cameras] == [
        ("image", *SIZE), ("wrist_image", *SIZE)]
    assert (meta.state_dim, meta.action_dim) == (7, 7) and meta.state_names is None
    assert meta.extra["source"]["format"] == "rlds" and meta.extra["source"]["split"] == "train"
    for e in range(3):
        assert_episode(reader, e, order[e])
    rec = meta.episodes["ep_000001"]
    assert rec["episode_metadata/file_path"] == "/raw/episode_1.h5"
    assert rec["rlds"] == {"file": shard(Path("x")).name, "record": 1, "steps": [0, 4]}
    result = validate(out, deep=True, progress=False)
    assert result.ok and not result.warnings, [str(p) for p in result.problems]


def test_other_split_and_episode_subset(toy, tmp_path):
    root, order = toy
    rep = convert_rlds(root, tmp_path / "val", split="val", video=LOSSLESS, progress=False)
    assert (rep.episodes, rep.frames) == (1, 4)
    assert_episode(DexdataReader(tmp_path / "val"), 0, order[3])
    rep = convert_rlds(root, tmp_path / "sub", episodes=[2, 0], video=LOSSLESS, progress=False)
    reader = DexdataReader(tmp_path / "sub")
    assert [e.name for e in reader.episodes] == ["ep_000000", "ep_000002"]
    assert_episode(reader, 1, order[2])


def test_sequence_examples_read_the_same(tmp_path):
    root, order = write_toy(tmp_path / "seq", sequence=True)
    rep = convert_rlds(root, tmp_path / "out", video=LOSSLESS, progress=False)
    assert (rep.episodes, rep.frames) == (3, 12)
    reader = DexdataReader(tmp_path / "out")
    for e in range(3):
        assert_episode(reader, e, order[e])
    assert reader.meta.episodes["ep_000002"]["episode_metadata/file_path"] == "/raw/episode_2.h5"


def test_gzip_shards(toy_copy, tmp_path):
    for p in toy_copy.glob("*.tfrecord-*"):
        p.write_bytes(gzip.compress(p.read_bytes()))
    rep = convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert (rep.episodes, rep.frames) == (3, 12)


def test_is_first_cuts_a_record_into_episodes(tmp_path):
    """A record holding two episodes (is_first on steps 0 and 3) becomes two."""
    steps = make_steps(0, 3) + make_steps(1, 4)
    rt.write_rlds(tmp_path / "two", {"train": [[steps]]}, STEPS)
    rep = convert_rlds(tmp_path / "two", tmp_path / "out", video=LOSSLESS, progress=False)
    assert (rep.episodes, rep.frames) == (2, 7)
    reader = DexdataReader(tmp_path / "out")
    assert_episode(reader, 0, steps[:3])
    assert_episode(reader, 1, steps[3:])
    assert reader.meta.episodes["ep_000001"]["rlds"]["steps"] == [3, 7]


# ---------------------------------------------------------------------------------------------- mapping

DROID_STEPS = {
    "observation/exterior_image_1_left": rt.image(*SIZE, "jpeg"),
    "observation/wrist_image_left": rt.image(*SIZE, "png"),
    "observation/joint_position": rt.tensor("float64", (3,)),
    "observation/gripper_position": rt.tensor("float64", (1,)),
    "action_dict/joint_velocity": rt.tensor("float64", (3,)),
    "action_dict/gripper_velocity": rt.tensor("float64", (1,)),
    "language_instruction_2": rt.text(),
    "is_first": rt.tensor("bool"),
}


@pytest.fixture(scope="module")
def droid(tmp_path_factory) -> tuple[Path, list[list[dict]]]:
    """Open-X's DROID layout in small: no observation/state and no action tensor, only their parts."""
    eps = []
    for e, n in enumerate([4, 3]):
        base = make_steps(e, n)
        eps.append([{"observation/exterior_image_1_left": s["observation/image"],
                     "observation/wrist_image_left": s["observation/wrist_image"],
                     "observation/joint_position": s["observation/state"][:3].astype(np.float64),
                     "observation/gripper_position": s["observation/state"][6:].astype(np.float64),
                     "action_dict/joint_velocity": s["action"][:3].astype(np.float64),
                     "action_dict/gripper_velocity": s["action"][3:4].astype(np.float64),
                     "language_instruction_2": f"alt {e}", "is_first": t == 0} for t, s in enumerate(base)])
    root = tmp_path_factory.mktemp("droid") / "droid"
    rt.write_rlds(root, {"train": [eps]}, DROID_STEPS, name="droid")
    return root, eps


def test_missing_state_names_the_candidates(droid, tmp_path):
    root, _ = droid
    with pytest.raises(DexdataError) as exc:
        convert_rlds(root, tmp_path / "out", progress=False)
    assert exc.value.where == str(root / "features.json")
    assert "no step feature 'observation/state' (--state)" in exc.value.message
    assert "observation/joint_position [3] float64" in exc.value.message
    with pytest.raises(DexdataError, match=r"'action_dict' is a dict of action_dict/joint_velocity \[3\]"):
        convert_rlds(root, tmp_path / "out", state=["joint_position", "gripper_position"], action=["action_dict"],
                     progress=False)


def test_named_mapping(droid, tmp_path):
    root, eps = droid
    rep = convert_rlds(root, tmp_path / "out", fps=15, cameras=[("exterior_image_1_left", "front")],
                       state=["joint_position", "gripper_position"],
                       action=["action_dict/joint_velocity", "action_dict/gripper_velocity"],
                       prompt_key="language_instruction_2", video=LOSSLESS, progress=False)
    assert rep.cameras == {"front": "observation/exterior_image_1_left"}
    assert any(s.startswith("observation/wrist_image_left") for s in rep.skipped)  # not asked for
    reader = DexdataReader(tmp_path / "out")
    meta = reader.meta
    assert meta.fps == 15 and [c.name for c in meta.cameras] == ["front"]
    assert meta.state_names == ["joint_position_0", "joint_position_1", "joint_position_2", "gripper_position"]
    assert meta.action_names == ["joint_velocity_0", "joint_velocity_1", "joint_velocity_2", "gripper_velocity"]
    for e, steps in enumerate(eps):
        table = reader.table(e)
        want = np.stack([np.concatenate([s["observation/joint_position"], s["observation/gripper_position"]])
                         for s in steps])
        np.testing.assert_array_equal(table.state, want.astype(np.float32))  # float_list holds float32
        assert table.prompts == [f"alt {e}"] * len(steps)
        got = reader.frames(e, meta.camera("front").key, list(range(len(steps))))
        assert all(np.array_equal(g, rt.decode_image(s["observation/exterior_image_1_left"]))
                   for g, s in zip(got, steps))


def test_unknown_camera_and_prompt(droid, tmp_path):
    root, _ = droid
    kw = dict(state=["joint_position"], action=["action_dict/joint_velocity"], progress=False)
    with pytest.raises(DexdataError, match="no step image 'top' .*observation/exterior_image_1_left"):
        convert_rlds(root, tmp_path / "out", cameras=[("top", None)], **kw)
    with pytest.raises(DexdataError, match="no text feature 'instruction'"):
        convert_rlds(root, tmp_path / "out", prompt_key="instruction", **kw)


# ---------------------------------------------------------------------------------------------- damage

def _flip(path: Path, offset: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x40
    path.write_bytes(bytes(raw))


def test_corrupt_data_crc_names_file_and_record(toy_copy, tmp_path):
    path = shard(toy_copy)
    head, n = rt.record_offsets(path)[1]
    _flip(path, head + 12 + n // 2)  # a byte inside record 1's data
    with pytest.raises(DexdataError) as exc:
        convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert exc.value.where == str(path)
    assert exc.value.message.startswith("record 1: the CRC-32C of its ") and "data does not match" in exc.value.message


def test_corrupt_length_crc(toy_copy, tmp_path):
    path = shard(toy_copy, i=1)
    _flip(path, 9)  # record 0's length CRC
    with pytest.raises(DexdataError) as exc:
        convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert exc.value.where == str(path)
    assert exc.value.message.startswith("record 0: the CRC-32C of its length does not match")


def test_cli_corrupt_crc(toy_copy, tmp_path, capsys):
    path = shard(toy_copy)
    head, n = rt.record_offsets(path)[0]
    _flip(path, head + 12 + 5)
    assert main(["data", "convert", "--from", "rlds", str(toy_copy), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: record 0: the CRC-32C of its ")
    assert err.count("\n") == 1 and "Traceback" not in err


def test_truncated_shard(toy_copy, tmp_path):
    path = shard(toy_copy)
    head, n = rt.record_offsets(path)[1]
    path.write_bytes(path.read_bytes()[: head + 12 + n - 3])
    with pytest.raises(DexdataError) as exc:
        convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert exc.value.where == str(path)
    assert exc.value.message.startswith(f"record 1: truncated: its data needs {n} bytes")


def test_record_that_is_not_an_example(toy_copy, tmp_path):
    path = shard(toy_copy, i=1)
    path.write_bytes(rt.frame(b"\x0a\xff\xff\x03junk"))  # field 1 claims far more bytes than there are
    with pytest.raises(DexdataError, match="record 0: not a tf.train.Example or SequenceExample"):
        convert_rlds(toy_copy, tmp_path / "out", progress=False)


def test_shard_lengths_are_checked(toy_copy, tmp_path):
    info = json.loads((toy_copy / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"] = ["3", "1"]
    (toy_copy / "dataset_info.json").write_text(json.dumps(info))
    with pytest.raises(DexdataError) as exc:
        convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert exc.value.where == str(shard(toy_copy)) and exc.value.message == "holds 2 records, dataset_info.json says 3"


def test_not_rlds(tmp_path, toy_copy):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DexdataError, match="not an RLDS dataset"):
        convert_rlds(tmp_path / "empty", tmp_path / "out", progress=False)
    (toy_copy / "features.json").unlink()
    with pytest.raises(DexdataError) as exc:
        convert_rlds(toy_copy, tmp_path / "out", progress=False)
    assert exc.value.where == str(toy_copy / "features.json") and exc.value.message.startswith("missing")
    with pytest.raises(DexdataError, match="no such folder"):
        convert_rlds(tmp_path / "nowhere", tmp_path / "out", progress=False)


def test_unknown_split(toy, tmp_path):
    root, _ = toy
    with pytest.raises(DexdataError, match="has no split 'test'; its splits are train, val"):
        convert_rlds(root, tmp_path / "out", split="test", progress=False)


# ---------------------------------------------------------------------------------------------- CLI

def test_cli_convert_rlds(toy, tmp_path, capsys):
    root, order = toy
    out = tmp_path / "out"
    assert main(["data", "convert", "--from", "rlds", str(root), str(out), "--codec", "h264-lossless",
                 "--camera", "wrist_image=wrist", "--fps", "5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"converted 3 episodes (12 frames) of toy_dataset (train) to {out} at 5 fps"
    assert lines[1] == "  cameras: wrist <- observation/wrist_image"
    assert lines[2] == "  state <- observation/state; action <- action; prompt <- language_instruction"
    reader = DexdataReader(out)
    assert [c.name for c in reader.meta.cameras] == ["wrist"] and reader.meta.fps == 5
    got = reader.frames(0, "images_1", [0, 1, 2])
    assert all(np.array_equal(g, s["_wrist"]) for g, s in zip(got, order[0]))


def test_cli_default_fps_is_said(toy, tmp_path, capsys):
    root, _ = toy
    assert main(["data", "convert", "--from", "rlds", str(root), str(tmp_path / "out"), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "converted 1 episodes (4 frames)" in out and "at 10 fps (RLDS records no frame rate: --fps sets it)" in out


def test_cli_rlds_options_refused_for_lerobot(tmp_path, capsys):
    assert main(["data", "convert", str(tmp_path), str(tmp_path / "out"), "--state", "a,b"]) == 2
    assert capsys.readouterr().err.strip() == "error: --state: applies to --from rlds only"


def test_cli_help_mentions_rlds(capsys):
    with pytest.raises(SystemExit):
        main(["data", "convert", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--from rlds" in text and "both CRCs of every record checked" in text and "--prompt-key" in text
