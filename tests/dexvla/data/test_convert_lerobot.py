"""LeRobot v3.0 -> Dexdata conversion (dexvla.data.convert.lerobot).

Sources are written by tests/dexvla/data/lerobot_v3.py in LeRobot 0.4's on-disk layout (AV1, keyframe
every 2 frames, all episodes of a camera in one mp4). The slow test at the end converts a dataset that a
real LeRobot install wrote (set DEXVLA_LEROBOT_PYTHON to its python).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import textwrap
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dexvla.cli import main
from dexvla.data.convert.lerobot import convert_lerobot
from dexvla.data.errors import DexdataError
from dexvla.data.meta import VideoSettings
from dexvla.data.paths import VIDEO_DIR
from dexvla.data.reader import DexdataReader
from dexvla.data.validate import validate
from dexvla.data.video import VideoEncoder, probe

from .helpers import decode_all, packet_bytes
from .lerobot_v3 import IMAGE_PREFIX, LeRobotV3Dataset, synthetic_frames, write_lerobot_v3

SIZE = (32, 48)
LENGTHS = [12, 16, 10]  # even: with g=2 every episode starts on a keyframe
TASKS = ["pick up the red cube", "put the cube on the mark", "pick up the red cube"]  # two distinct tasks
CAMS = ["cam_high", "cam_wrist"]
STATE_NAMES = [f"j{i}" for i in range(7)]
ACTION_NAMES = [f"a{i}" for i in range(7)]
TOLERANCE = 6.0  # mean absolute error (of 255) allowed for a re-encoded frame against the original


# ---------------------------------------------------------------------------------------------- helpers

def with_extras(episodes: list[list[dict]]) -> list[list[dict]]:
    """Add LeRobot-style extra per-frame features: a float32 reward and a bool done flag."""
    for e, ep in enumerate(episodes):
        for t, fr in enumerate(ep):
            fr["next.reward"] = np.float32((t + 1) / (len(ep) + e + 0.3))  # not a round decimal
            fr["next.done"] = np.bool_(t == len(ep) - 1)
    return episodes




def source_segment(ds: LeRobotV3Dataset, cam: str, e: int, cache: dict) -> list[np.ndarray]:
    """Episode ``e`` of camera ``cam`` decoded from the source's shared mp4."""
    path = ds.video_path(IMAGE_PREFIX + cam, ds.file_index(e))
    if path not in cache:
        cache[path] = decode_all(path)
    a, b = ds.segment(e)
    return cache[path][a:b]


def episode_video(reader: DexdataReader, e: int, cam: str) -> Path:
    col = reader.table(e).media[reader.meta.camera(cam).key]
    assert len(col.urls) == 1
    return reader.root / VIDEO_DIR / col.urls[0]


def all_frames(reader: DexdataReader, e: int, cam: str) -> list[np.ndarray]:
    return reader.frames(e, reader.meta.camera(cam).key, list(range(reader.episodes[e].frames)))


def mean_abs_error(got: list[np.ndarray], want: list[np.ndarray]) -> float:
    assert len(got) == len(want)
    return float(np.mean([np.abs(g.astype(np.int16) - w.astype(np.int16)).mean() for g, w in zip(got, want)]))


def assert_clean(root: Path) -> None:
    rep = validate(root, deep=True, progress=False)
    assert rep.ok, [str(p) for p in rep.problems]
    assert not rep.warnings, [str(w) for w in rep.warnings]


def assert_vectors_exact(reader: DexdataReader, ep_index: int, frames: list[dict]) -> None:
    table = reader.table(ep_index)
    want_state = np.stack([f["state"] for f in frames]).astype(np.float32)
    want_action = np.stack([f["action"] for f in frames]).astype(np.float32)
    assert table.state.dtype == np.float32 and table.action.dtype == np.float32
    assert table.action_stored
    np.testing.assert_array_equal(table.state.view(np.uint32), want_state.view(np.uint32))  # bit-exact
    np.testing.assert_array_equal(table.action.view(np.uint32), want_action.view(np.uint32))


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> LeRobotV3Dataset:
    """3 episodes (12, 16, 10 frames), 2 AV1 cameras, 2 tasks, reward/done extras, robot 'koch'."""
    episodes = with_extras(synthetic_frames(3, LENGTHS, seed=7, size=SIZE, tasks=TASKS))
    return write_lerobot_v3(tmp_path_factory.mktemp("lerobot") / "src", episodes, robot_type="koch",
                            state_names=STATE_NAMES, action_names=ACTION_NAMES)


@pytest.fixture(scope="module")
def converted(source, tmp_path_factory):
    dst = tmp_path_factory.mktemp("dexdata") / "dst"
    return convert_lerobot(source.root, dst, progress=False), dst


@pytest.fixture
def src_copy(source, tmp_path) -> Path:
    """A private copy of the source, to break."""
    dst = tmp_path / "src"
    shutil.copytree(source.root, dst)
    return dst


# ---------------------------------------------------------------------------------------------- the writer

def test_writer_layout(source):
    """The helper writes LeRobot 0.4's v3.0 layout (sanity check of the test fixture itself)."""
    root = source.root
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert info["splits"] == {"train": "0:3"}
    cam = info["features"]["observation.images.cam_high"]
    assert cam["dtype"] == "video" and cam["shape"] == [*SIZE, 3]
    assert cam["info"]["video.codec"] == "av1" and cam["info"]["video.pix_fmt"] == "yuv420p"
    assert info["features"]["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    data = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert str(data.field("observation.state").type) == "fixed_size_list<element: float>[7]"
    assert data.field("timestamp").type == pa.float32() and data.field("task_index").type == pa.int64()
    assert not any(n.startswith(IMAGE_PREFIX) for n in data.names)
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["length"] for r in eps] == LENGTHS
    assert [r["tasks"] for r in eps] == [[t] for t in TASKS]
    assert eps[1]["videos/observation.images.cam_wrist/from_timestamp"] == pytest.approx(1.2)
    assert eps[1]["videos/observation.images.cam_wrist/to_timestamp"] == pytest.approx(2.8)
    assert eps[2]["dataset_from_index"] == 28 and eps[2]["dataset_to_index"] == 38
    assert eps[0]["stats/observation.images.cam_high/mean"] and eps[0]["stats/action/q99"]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == TASKS[:2]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["observation.state"]["count"] == [sum(LENGTHS)]
    for key in source.camera_keys:
        with av.open(str(source.video_path(key))) as c:
            s = c.streams.video[0]
            assert s.codec_context.name in ("libdav1d", "libaom-av1", "av1")
            keys = [p.is_keyframe for p in c.demux(s) if p.size]
        assert keys == [i % 2 == 0 for i in range(sum(LENGTHS))]  # g=2


# ---------------------------------------------------------------------------------------------- round trip

def test_round_trip_copies_every_video(source, converted):
    rep, dst = converted
    assert (rep.episodes, rep.frames) == (3, sum(LENGTHS))
    assert rep.videos_copied == 3 * 2 and rep.videos_reencoded == 0
    assert rep.skipped_features == []
    reader = DexdataReader(dst)
    assert reader.num_episodes == 3 and len(reader) == sum(LENGTHS)
    assert [e.name for e in reader.episodes] == ["ep_000000", "ep_000001", "ep_000002"]
    assert [e.frames for e in reader.episodes] == LENGTHS
    for e, frames in enumerate(source.episodes):
        assert_vectors_exact(reader, e, frames)
        assert reader.table(e).prompts == [TASKS[e]] * LENGTHS[e]


def test_round_trip_extra_features(source, converted):
    _rep, dst = converted
    reader = DexdataReader(dst)
    for e, frames in enumerate(source.episodes):
        table = reader.table(e)
        for t, fr in enumerate(frames):
            line = table.line(t)
            assert np.float32(line["next.reward"]) == fr["next.reward"]  # float32 survives the JSON trip
            assert line["next.done"] is bool(fr["next.done"])
            for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                assert k not in line  # LeRobot's bookkeeping columns are not copied as extras


def test_round_trip_frames_identical_to_source(source, converted):
    """Packets are copied, so decoded pixels equal decoding the source mp4 itself."""
    _rep, dst = converted
    reader = DexdataReader(dst)
    cache: dict = {}
    for e in range(3):
        for cam in CAMS:
            want = source_segment(source, cam, e, cache)
            got = all_frames(reader, e, cam)
            assert len(got) == LENGTHS[e]
            for t, (g, w) in enumerate(zip(got, want)):
                assert np.array_equal(g, w), f"episode {e} {cam} frame {t}"
            # and the file holds the very packets of the source segment
            src_packets = packet_bytes(source.video_path(IMAGE_PREFIX + cam))
            a, b = source.segment(e)
            assert packet_bytes(episode_video(reader, e, cam)) == src_packets[a:b]
            assert probe(episode_video(reader, e, cam))["codec"] in ("libdav1d", "libaom-av1", "av1")
            # close to what was recorded (AV1 crf 30)
            assert mean_abs_error(got, [f["images"][cam] for f in source.episodes[e]]) < TOLERANCE


def test_round_trip_validates(converted):
    _rep, dst = converted
    assert_clean(dst)


def test_round_trip_meta(source, converted):
    _rep, dst = converted
    meta = DexdataReader(dst).meta
    assert meta.fps == 10
    assert [c.name for c in meta.cameras] == CAMS  # "observation.images." dropped
    assert [(c.height, c.width) for c in meta.cameras] == [SIZE, SIZE]
    assert meta.state_names == STATE_NAMES and meta.action_names == ACTION_NAMES
    assert (meta.state_dim, meta.action_dim) == (7, 7)
    assert meta.robot == "koch"
    assert meta.extra["source"]["format"] == "lerobot"
    assert meta.extra["source"]["codebase_version"] == "v3.0"
    assert meta.episodes["ep_000001"]["lerobot_episode_index"] == 1
    assert meta.episodes["ep_000001"]["action_source"] == "stored"


def test_several_data_and_video_files(tmp_path):
    """Episodes spread over data/file-000, file-001 and videos/<key>/file-000, file-001."""
    ds = write_lerobot_v3(tmp_path / "src", n_episodes=3, lengths=[10, 8, 6], seed=1, size=SIZE,
                          episodes_per_file=2)
    assert ds.data_path(1).exists() and ds.video_path(ds.camera_keys[0], 1).exists()
    rep = convert_lerobot(ds.root, tmp_path / "dst", progress=False)
    assert (rep.videos_copied, rep.videos_reencoded) == (6, 0)
    reader = DexdataReader(tmp_path / "dst")
    cache: dict = {}
    for e in range(3):
        assert_vectors_exact(reader, e, ds.episodes[e])
        for cam in CAMS:
            got, want = all_frames(reader, e, cam), source_segment(ds, cam, e, cache)
            assert len(got) == len(want) == ds.lengths[e]
            assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert_clean(tmp_path / "dst")


def test_episodes_encoded_one_by_one_are_all_copied(tmp_path):
    """LeRobot encodes each episode on its own and joins the files: odd lengths still start on keyframes."""
    ds = write_lerobot_v3(tmp_path / "src", n_episodes=3, lengths=[11, 15, 9], seed=2, size=SIZE,
                          encode_per_episode=True)
    rep = convert_lerobot(ds.root, tmp_path / "dst", progress=False)
    assert (rep.videos_copied, rep.videos_reencoded) == (6, 0)
    reader = DexdataReader(tmp_path / "dst")
    cache: dict = {}
    for e in range(3):
        for cam in CAMS:
            got, want = all_frames(reader, e, cam), source_segment(ds, cam, e, cache)
            assert len(got) == ds.lengths[e] and all(np.array_equal(g, w) for g, w in zip(got, want))
    assert_clean(tmp_path / "dst")


# ---------------------------------------------------------------------------------------------- fallback

@pytest.mark.parametrize("lengths,gop", [([11, 15, 9], 2), ([12, 16, 10], 8)], ids=["odd-lengths-g2", "g8"])
def test_fallback_reencodes_episodes_off_the_keyframe_grid(tmp_path, lengths, gop):
    ds = write_lerobot_v3(tmp_path / "src", n_episodes=3, lengths=lengths, seed=3, size=SIZE, gop=gop)
    off_grid = [e for e in range(3) if not ds.starts_on_keyframe(e)]
    assert off_grid and len(off_grid) < 3  # the case is what it says: some copied, some not
    target = VideoSettings(codec="h264", crf=18, gop=4)
    rep = convert_lerobot(ds.root, tmp_path / "dst", video=target, progress=False)
    assert rep.videos_reencoded == 2 * len(off_grid)
    assert rep.videos_copied == 2 * (3 - len(off_grid))
    assert rep.frames == sum(lengths)
    reader = DexdataReader(tmp_path / "dst")
    assert [e.frames for e in reader.episodes] == lengths
    cache: dict = {}
    for e in range(3):
        assert_vectors_exact(reader, e, ds.episodes[e])
        for cam in CAMS:
            got = all_frames(reader, e, cam)
            assert len(got) == lengths[e]
            src = source_segment(ds, cam, e, cache)
            codec = probe(episode_video(reader, e, cam))["codec"]
            if e in off_grid:
                assert codec == "h264"  # re-encoded with the target settings
                assert mean_abs_error(got, [f["images"][cam] for f in ds.episodes[e]]) < TOLERANCE
                assert mean_abs_error(got, src) < TOLERANCE
            else:
                assert codec != "h264"
                assert all(np.array_equal(g, w) for g, w in zip(got, src))
    assert_clean(tmp_path / "dst")


def test_image_storage_is_reencoded(tmp_path):
    """Cameras stored as PNG images in the data parquet (dtype "image") become videos."""
    ds = write_lerobot_v3(tmp_path / "src", n_episodes=3, lengths=[6, 5, 7], seed=4, size=SIZE,
                          image_storage="image")
    cell = pq.read_table(ds.data_path(0)).column(IMAGE_PREFIX + "cam_high")[0].as_py()
    assert cell["bytes"][:8] == b"\x89PNG\r\n\x1a\n" and cell["path"].endswith(".png")
    rep = convert_lerobot(ds.root, tmp_path / "dst", progress=False)
    assert (rep.episodes, rep.frames) == (3, 18)
    assert (rep.videos_copied, rep.videos_reencoded) == (0, 6)
    reader = DexdataReader(tmp_path / "dst")
    assert [c.name for c in reader.meta.cameras] == CAMS
    for e in range(3):
        assert_vectors_exact(reader, e, ds.episodes[e])
        for cam in CAMS:
            got = all_frames(reader, e, cam)
            assert len(got) == ds.lengths[e]
            assert got[0].shape == (*SIZE, 3)
            assert mean_abs_error(got, [f["images"][cam] for f in ds.episodes[e]]) < TOLERANCE
    assert_clean(tmp_path / "dst")


# ---------------------------------------------------------------------------------------------- subset

def test_episode_subset(source, tmp_path):
    rep = convert_lerobot(source.root, tmp_path / "dst", episodes=[2, 0], progress=False)
    assert (rep.episodes, rep.frames) == (2, LENGTHS[0] + LENGTHS[2])
    assert (rep.videos_copied, rep.videos_reencoded) == (4, 0)
    reader = DexdataReader(tmp_path / "dst")
    assert [e.name for e in reader.episodes] == ["ep_000000", "ep_000002"]
    assert [e.frames for e in reader.episodes] == [LENGTHS[0], LENGTHS[2]]
    cache: dict = {}
    for i, e in enumerate([0, 2]):
        assert_vectors_exact(reader, i, source.episodes[e])
        assert reader.table(i).prompts == [TASKS[e]] * LENGTHS[e]
        assert reader.meta.episodes[f"ep_{e:06d}"]["lerobot_episode_index"] == e
        for cam in CAMS:
            got, want = all_frames(reader, i, cam), source_segment(source, cam, e, cache)
            assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert_clean(tmp_path / "dst")


# ---------------------------------------------------------------------------------------------- errors

def _no_info(src: Path) -> str:
    (src / "meta" / "info.json").unlink()
    return "meta/info.json"


def _old_version(src: Path) -> str:
    path = src / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["codebase_version"] = "v2.1"
    path.write_text(json.dumps(info))
    return "meta/info.json"


def _no_video(src: Path) -> str:
    rel = "videos/observation.images.cam_wrist/chunk-000/file-000.mp4"
    (src / rel).unlink()
    return rel


def _short_episode(src: Path) -> str:
    """Drop the last frame of episode 1 from the data parquet (meta/episodes still says 16)."""
    rel = "data/chunk-000/file-000.parquet"
    table = pq.read_table(src / rel)
    ep = table.column("episode_index").to_numpy()
    keep = np.ones(len(ep), dtype=bool)
    keep[np.flatnonzero(ep == 1)[-1]] = False
    pq.write_table(table.filter(pa.array(keep)), src / rel)
    return rel


def _no_tasks(src: Path) -> str:
    (src / "meta" / "tasks.parquet").unlink()
    return "meta/tasks.parquet"


BREAKAGES = {
    "missing-info": (_no_info, "not a LeRobot dataset"),
    "v2.1": (_old_version, "'v2.1'"),
    "missing-video": (_no_video, "missing (episode 0, observation.images.cam_wrist)"),
    "short-episode": (_short_episode, "episode 1 has 15 frames, meta/episodes says 16"),
    "missing-tasks": (_no_tasks, "missing"),
}


@pytest.mark.parametrize("breakage", list(BREAKAGES))
def test_errors_name_the_file(src_copy, tmp_path, breakage):
    damage, message = BREAKAGES[breakage]
    rel = damage(src_copy)
    with pytest.raises(DexdataError) as exc:
        convert_lerobot(src_copy, tmp_path / "dst", progress=False)
    assert exc.value.where == str(src_copy / rel)
    assert str(exc.value).startswith(f"{src_copy / rel}: ")
    assert message in exc.value.message


@pytest.mark.parametrize("breakage", list(BREAKAGES))
def test_cli_errors(src_copy, tmp_path, capsys, breakage):
    damage, message = BREAKAGES[breakage]
    rel = damage(src_copy)
    assert main(["data", "convert", str(src_copy), str(tmp_path / "dst")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {src_copy / rel}: ")
    assert message in err
    assert "Traceback" not in err


def test_version_error_says_what_to_do(src_copy, tmp_path):
    _old_version(src_copy)
    with pytest.raises(DexdataError, match=r"only the v3\.0 layout is supported"):
        convert_lerobot(src_copy, tmp_path / "dst", progress=False)
    assert not (tmp_path / "dst").exists()  # refused before anything was written


# ---------------------------------------------------------------------------------------------- bad sources
# Damaged or inconsistent sources: each gives a DexdataError naming the file at fault (once: tracebacks,
# or a silent success with nothing converted).

def _junk_video(src: Path) -> str:
    rel = "videos/observation.images.cam_wrist/chunk-000/file-000.mp4"
    path = src / rel
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated: the moov box is gone
    return rel


def _junk_data(src: Path) -> str:
    rel = "data/chunk-000/file-000.parquet"
    (src / rel).write_bytes(b"not parquet")
    return rel


def _junk_episodes(src: Path) -> str:
    rel = "meta/episodes/chunk-000/file-000.parquet"
    (src / rel).write_bytes(b"not parquet")
    return rel


def _no_video_columns(src: Path) -> str:
    rel = "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(src / rel)
    pq.write_table(t.drop([c for c in t.column_names if c.startswith("videos/observation.images.cam_wrist/")]),
                   src / rel)
    return rel


def _short_video(src: Path) -> str:
    """cam_wrist's mp4 holds 30 frames, but episode 2 needs frames 28..37."""
    rel = "videos/observation.images.cam_wrist/chunk-000/file-000.mp4"
    frames = decode_all(src / rel)
    (src / rel).unlink()
    with VideoEncoder(src / rel, SIZE[1], SIZE[0], 10, VideoSettings(codec="av1", crf=30, gop=2)) as enc:
        for f in frames[:30]:
            enc.write(f)
    return rel


@pytest.mark.parametrize("damage", [_junk_video, _junk_data, _junk_episodes, _no_video_columns],
                         ids=["truncated-mp4", "junk-data-parquet", "junk-episodes-parquet", "no-video-columns"])
def test_unreadable_source_files_give_dexdata_errors(src_copy, tmp_path, capsys, damage):
    rel = damage(src_copy)
    assert main(["data", "convert", str(src_copy), str(tmp_path / "dst")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {src_copy / rel}: ")


def test_short_video_names_the_video(src_copy, tmp_path):
    rel = _short_video(src_copy)
    with pytest.raises(DexdataError) as exc:
        convert_lerobot(src_copy, tmp_path / "dst", progress=False)
    assert "ends before frame" in exc.value.message
    assert exc.value.where == str(src_copy / rel)


def test_unknown_episode_index_is_an_error(source, tmp_path):
    with pytest.raises(DexdataError, match="5"):
        convert_lerobot(source.root, tmp_path / "dst", episodes=[5], progress=False)


# ---------------------------------------------------------------------------------------------- CLI

def test_cli_convert(source, tmp_path, capsys):
    dst = tmp_path / "dst"
    assert main(["data", "convert", str(source.root), str(dst)]) == 0
    out = capsys.readouterr().out
    assert out.strip() == (f"converted 3 episodes ({sum(LENGTHS)} frames) to {dst}: 6 videos copied as they were, "
                           f"0 re-encoded")
    reader = DexdataReader(dst)
    assert [e.frames for e in reader.episodes] == LENGTHS
    assert_clean(dst)


def test_cli_convert_episode_subset(source, tmp_path, capsys):
    dst = tmp_path / "dst"
    assert main(["data", "convert", str(source.root), str(dst), "--episodes", "1"]) == 0
    assert "converted 1 episodes (16 frames)" in capsys.readouterr().out
    reader = DexdataReader(dst)
    assert [e.name for e in reader.episodes] == ["ep_000001"]
    assert_vectors_exact(reader, 0, source.episodes[1])


# ---------------------------------------------------------------------------------------------- real LeRobot

LEROBOT_SCRIPT = textwrap.dedent('''
    import sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, frames_file = sys.argv[1], sys.argv[2]
    z = np.load(frames_file)
    lengths, tasks = z["lengths"].tolist(), z["tasks"].tolist()
    h, w = z["cam_high"].shape[1:3]
    cams = ["observation.images.cam_high", "observation.images.cam_wrist"]
    features = {c: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]} for c in cams}
    features["observation.state"] = {"dtype": "float32", "shape": (7,), "names": [f"j{i}" for i in range(7)]}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]}
    ds = LeRobotDataset.create(repo_id="local/t", root=root, fps=10, features=features, use_videos=True)
    i = 0
    for e, n in enumerate(lengths):
        for t in range(n):
            ds.add_frame({cams[0]: z["cam_high"][i], cams[1]: z["cam_wrist"][i], "observation.state": z["state"][i],
                          "action": z["action"][i], "task": tasks[e]})
            i += 1
        ds.save_episode()
    ds.finalize()
    print("LEROBOT WROTE", i)
''')


@pytest.mark.slow
def test_dataset_written_by_real_lerobot(tmp_path):
    python = os.environ.get("DEXVLA_LEROBOT_PYTHON")
    if not python:
        pytest.skip("set DEXVLA_LEROBOT_PYTHON to a python with lerobot installed to run this test")
    if not Path(python).exists():
        pytest.skip(f"DEXVLA_LEROBOT_PYTHON={python} does not exist")
    lengths, tasks = [12, 15, 10], ["pick the cube", "place the cube", "pick the cube"]
    episodes = synthetic_frames(3, lengths, seed=11, size=SIZE, tasks=tasks)
    flat = [f for ep in episodes for f in ep]
    frames_file = tmp_path / "frames.npz"
    np.savez(frames_file, lengths=np.array(lengths), tasks=np.array(tasks),
             cam_high=np.stack([f["images"]["cam_high"] for f in flat]),
             cam_wrist=np.stack([f["images"]["cam_wrist"] for f in flat]),
             state=np.stack([f["state"] for f in flat]), action=np.stack([f["action"] for f in flat]))
    (tmp_path / "write.py").write_text(LEROBOT_SCRIPT)
    src = tmp_path / "lerobot"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "SVT_LOG": "1",
           "HF_HOME": str(tmp_path / "hf"), "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot")}
    proc = subprocess.run([python, str(tmp_path / "write.py"), str(src), str(frames_file)], env=env,
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"LEROBOT WROTE {sum(lengths)}" in proc.stdout
    assert json.loads((src / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"

    rep = convert_lerobot(src, tmp_path / "dst", progress=False)
    assert (rep.episodes, rep.frames) == (3, sum(lengths))
    assert (rep.videos_copied, rep.videos_reencoded) == (6, 0)  # LeRobot starts every episode on a keyframe
    reader = DexdataReader(tmp_path / "dst")
    assert [e.frames for e in reader.episodes] == lengths
    assert [c.name for c in reader.meta.cameras] == CAMS
    assert reader.meta.state_names == STATE_NAMES and reader.meta.action_names == ACTION_NAMES
    rows = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    info = json.loads((src / "meta" / "info.json").read_text())
    decoded: dict = {}
    for e, row in enumerate(rows):
        assert_vectors_exact(reader, e, episodes[e])
        assert reader.table(e).prompts == [tasks[e]] * lengths[e]
        for cam in CAMS:
            key = IMAGE_PREFIX + cam
            path = src / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                   file_index=row[f"videos/{key}/file_index"])
            if path not in decoded:
                decoded[path] = decode_all(path)
            a = round(row[f"videos/{key}/from_timestamp"] * 10)
            want = decoded[path][a: a + lengths[e]]
            got = all_frames(reader, e, cam)
            assert len(got) == len(want) == lengths[e]
            assert all(np.array_equal(g, w) for g, w in zip(got, want)), f"episode {e} {cam}"
            assert mean_abs_error(got, [f["images"][cam] for f in episodes[e]]) < TOLERANCE
    assert_clean(tmp_path / "dst")
