"""Dexdata -> LeRobot v3.0 export (dexvla.data.convert.lerobot_export), read back with the converter.

The layout is checked against tests/dexvla/data/lerobot_v3.py, which writes LeRobot 0.4's v3.0 layout on
its own; the slow test at the end reads an export with a real LeRobot install (set DEXVLA_LEROBOT_PYTHON).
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
import pyarrow.parquet as pq
import pytest

from dexvla.cli import main
from dexvla.data.convert.lerobot import convert_lerobot
from dexvla.data.convert.lerobot_export import export_lerobot
from dexvla.data.errors import DexdataError
from dexvla.data.meta import CameraSpec, DatasetMeta, VideoSettings
from dexvla.data.paths import VIDEO_DIR
from dexvla.data.reader import DexdataReader
from dexvla.data.synthetic import synthetic_episode
from dexvla.data.writer import DexdataWriter

from .helpers import decode_all, packet_bytes
from .lerobot_v3 import DATA_PATH, EPISODES_PATH, IMAGE_PREFIX, VIDEO_PATH, encode_png, write_lerobot_v3

SIZE = (32, 48)  # height, width
FPS = 10
LENGTHS = [12, 15, 9]
TASKS = ["pick up the red cube", "put the cube on the mark", "pick up the red cube"]
CAMS = ["cam_high", "cam_wrist"]
STATE_NAMES = [f"j{i}" for i in range(7)]
TOLERANCE = 6.0  # mean absolute error (of 255) allowed for a re-encoded frame


# ---------------------------------------------------------------------------------------------- helpers

def episode_frames(e: int, n: int) -> list[dict]:
    return list(synthetic_episode(np.random.default_rng([5, e]), n, SIZE))


def write_dexdata(root: Path, lengths: list[int], *, extras: bool = True, stored: tuple[int, ...] = (0, 2),
                  video: VideoSettings | None = None, first: int = 0) -> Path:
    """Episodes ``first``.. with synthetic frames; actions stored in ``stored`` episodes (the others derive
    them); with ``extras`` every frame carries reward (float32), done (bool), note (str), gains (3 floats) and
    sim (an object)."""
    meta = DatasetMeta(fps=FPS, cameras=[CameraSpec(c, *SIZE) for c in CAMS], state_names=STATE_NAMES,
                       robot="koch", non_delta_dims=[6], video=video or VideoSettings())
    with DexdataWriter(root, meta) as w:
        for i, n in enumerate(lengths):
            e = first + i
            frames = episode_frames(e, n)
            with w.episode(name=f"ep_{e:06d}", prompt=TASKS[e % len(TASKS)]) as ep:
                for t, fr in enumerate(frames):
                    action = None
                    if e in stored:
                        action = frames[min(t + 1, n - 1)]["state"] + np.float32(0.001) * np.arange(7, dtype=np.float32)
                    kw = {}
                    if extras:
                        kw = {"reward": np.float32((t + 1) / (n + e + 0.3)), "done": t == n - 1,
                              "note": f"step {t}", "gains": [0.5 * t, 1.0 / (e + 3), 2.0], "sim": {"q": [t]}}
                    ep.add_frame(images=fr["images"], state=fr["state"], action=action, **kw)
    return root




def all_frames(reader: DexdataReader, e: int, cam: str) -> list[np.ndarray]:
    return reader.frames(e, reader.meta.camera(cam).key, list(range(reader.episodes[e].frames)))


def episode_video(reader: DexdataReader, e: int, cam: str) -> Path:
    col = reader.table(e).media[reader.meta.camera(cam).key]
    return reader.root / VIDEO_DIR / col.urls[0]


def mean_abs_error(got: list[np.ndarray], want: list[np.ndarray]) -> float:
    assert len(got) == len(want)
    return float(np.mean([np.abs(g.astype(np.int16) - w.astype(np.int16)).mean() for g, w in zip(got, want)]))


def assert_arrays_exact(src: DexdataReader, back: DexdataReader) -> None:
    assert back.num_episodes == src.num_episodes
    for e in range(src.num_episodes):
        a, b = src.table(e), back.table(e)
        np.testing.assert_array_equal(b.state.view(np.uint32), a.state.view(np.uint32))  # bit-exact
        np.testing.assert_array_equal(b.action.view(np.uint32), a.action.view(np.uint32))
        assert b.prompts == a.prompts


def episode_rows(root: Path) -> list[dict]:
    rows = [r for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            for r in pq.read_table(f).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])


def segment(root: Path, row: dict, cam: str, cache: dict) -> list[np.ndarray]:
    """An episode's frames of ``cam`` decoded from the exported shared mp4, by its [from, to) timestamps."""
    key = IMAGE_PREFIX + cam
    path = root / VIDEO_PATH.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                    file_index=row[f"videos/{key}/file_index"])
    if path not in cache:
        cache[path] = decode_all(path)
    a = round(row[f"videos/{key}/from_timestamp"] * FPS)
    b = round(row[f"videos/{key}/to_timestamp"] * FPS)
    return cache[path][a:b]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return write_dexdata(tmp_path_factory.mktemp("dexdata") / "src", LENGTHS)


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory):
    dst = tmp_path_factory.mktemp("lerobot") / "out"
    return export_lerobot(source, dst, progress=False), dst


@pytest.fixture(scope="module")
def back(exported, tmp_path_factory):
    _rep, dst = exported
    out = tmp_path_factory.mktemp("back") / "dexdata"
    return convert_lerobot(dst, out, progress=False), out


# ---------------------------------------------------------------------------------------------- round trip

def test_report(exported):
    rep, _dst = exported
    assert (rep.episodes, rep.frames) == (3, sum(LENGTHS))
    assert (rep.videos_copied, rep.videos_reencoded) == (6, 0) and rep.reencoded == []
    assert rep.derived_actions == 1  # episode 1 stores none
    assert any("'sim'" in s for s in rep.skipped)  # an object: no LeRobot feature holds it
    assert any("non_delta_dims" in s for s in rep.skipped)


def test_round_trip_arrays_bit_exact(source, back):
    rep, out = back
    assert (rep.episodes, rep.frames) == (3, sum(LENGTHS))
    assert_arrays_exact(DexdataReader(source), DexdataReader(out))


def test_round_trip_copies_packets_both_ways(source, back):
    """Copied on export and copied back: the very packets of the source, so the very pixels."""
    rep, out = back
    assert (rep.videos_copied, rep.videos_reencoded) == (6, 0)
    src, dst = DexdataReader(source), DexdataReader(out)
    for e in range(3):
        for cam in CAMS:
            assert packet_bytes(episode_video(dst, e, cam)) == packet_bytes(episode_video(src, e, cam))
            got, want = all_frames(dst, e, cam), all_frames(src, e, cam)
            assert len(got) == LENGTHS[e] and all(np.array_equal(g, w) for g, w in zip(got, want))


def test_round_trip_extra_keys(source, back):
    _rep, out = back
    src, dst = DexdataReader(source), DexdataReader(out)
    for e in range(3):
        for t in range(LENGTHS[e]):
            a, b = src.table(e).line(t), dst.table(e).line(t)
            for k in ("reward", "done", "note", "gains"):
                assert b[k] == a[k] and type(b[k]) is type(a[k]), (k, a[k], b[k])
            assert "sim" not in b


def test_exported_videos_hold_each_episode_at_its_timestamps(source, exported):
    """What LeRobotDataset relies on: frame i of the shared mp4 is at i / fps, and an episode's frames lie in
    [from_timestamp, to_timestamp)."""
    _rep, dst = exported
    src = DexdataReader(source)
    rows = episode_rows(dst)
    starts = np.cumsum([0] + LENGTHS)
    cache: dict = {}
    for cam in CAMS:
        with av.open(str(dst / VIDEO_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=0, file_index=0))) as c:
            times = [float(f.time) for f in c.decode(video=0)]
        np.testing.assert_allclose(times, np.arange(sum(LENGTHS)) / FPS, atol=1e-9)
    for e, row in enumerate(rows):
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (starts[e], starts[e + 1])
        for cam in CAMS:
            key = IMAGE_PREFIX + cam
            assert row[f"videos/{key}/from_timestamp"] == pytest.approx(starts[e] / FPS)
            assert row[f"videos/{key}/to_timestamp"] == pytest.approx(starts[e + 1] / FPS)
            got = segment(dst, row, cam, cache)
            assert all(np.array_equal(g, w) for g, w in zip(got, all_frames(src, e, cam))) and len(got) == LENGTHS[e]


def test_frames_table(source, exported):
    _rep, dst = exported
    table = pq.read_table(dst / DATA_PATH.format(chunk_index=0, file_index=0))
    assert table.num_rows == sum(LENGTHS)
    src = DexdataReader(source)
    ep = table.column("episode_index").to_numpy()
    for e in range(3):
        sub = table.filter(ep == e)
        n = LENGTHS[e]
        np.testing.assert_array_equal(sub.column("frame_index").to_numpy(), np.arange(n))
        np.testing.assert_array_equal(sub.column("index").to_numpy(), np.arange(n) + sum(LENGTHS[:e]))
        np.testing.assert_array_equal(sub.column("timestamp").to_numpy(), (np.arange(n) / FPS).astype(np.float32))
        state = np.stack(sub.column("observation.state").to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(state.view(np.uint32), src.table(e).state.view(np.uint32))
    tasks = pq.read_table(dst / "meta" / "tasks.parquet").to_pylist()
    assert [(t["task_index"], t["__index_level_0__"]) for t in tasks] == [(0, TASKS[0]), (1, TASKS[1])]
    np.testing.assert_array_equal(table.column("task_index").to_numpy(),
                                  np.repeat([0, 1, 0], LENGTHS))
    pandas = json.loads(pq.read_schema(dst / "meta" / "tasks.parquet").metadata[b"pandas"])
    assert pandas["index_columns"] == ["__index_level_0__"]  # pandas reads the task strings as the index


def test_info(exported):
    _rep, dst = exported
    info = json.loads((dst / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert info["fps"] == FPS and isinstance(info["fps"], int)
    assert info["robot_type"] == "koch" and info["splits"] == {"train": "0:3"}
    feats = info["features"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [7], "names": STATE_NAMES}
    assert feats["action"]["shape"] == [7]
    assert feats["reward"] == {"dtype": "float32", "shape": [1], "names": None}  # exact in float32
    assert feats["gains"] == {"dtype": "float64", "shape": [3], "names": None}  # 1/3 is not
    assert feats["done"]["dtype"] == "bool" and feats["note"]["dtype"] == "string"
    assert "sim" not in feats
    cam = feats[IMAGE_PREFIX + "cam_high"]
    assert cam["dtype"] == "video" and cam["shape"] == [*SIZE, 3]
    assert cam["info"]["video.codec"] == "h264" and cam["info"]["video.pix_fmt"] == "yuv420p"
    assert cam["info"]["video.fps"] == FPS
    stats = json.loads((dst / "meta" / "stats.json").read_text())
    assert stats["observation.state"]["count"] == [sum(LENGTHS)]
    assert np.asarray(stats[IMAGE_PREFIX + "cam_high"]["mean"]).shape == (3, 1, 1)
    assert "note" not in stats  # strings have no statistics


def test_stats_are_the_frames_statistics(source, exported):
    _rep, dst = exported
    src = DexdataReader(source)
    stats = json.loads((dst / "meta" / "stats.json").read_text())
    state = np.concatenate([src.table(e).state for e in range(3)]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(stats["observation.state"]["min"], state.min(0))
    np.testing.assert_array_equal(stats["observation.state"]["max"], state.max(0))
    assert stats["index"]["min"] == [0] and stats["index"]["max"] == [sum(LENGTHS) - 1]
    rows = episode_rows(dst)
    ep_state = src.table(1).state.astype(np.float64)
    np.testing.assert_allclose(rows[1]["stats/observation.state/q50"], np.quantile(ep_state, 0.5, axis=0))
    pixels = np.concatenate([np.stack(all_frames(src, e, "cam_high")) for e in range(3)]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.ravel(stats[IMAGE_PREFIX + "cam_high"]["mean"]), pixels.mean(0), rtol=1e-9)


# ---------------------------------------------------------------------------------------------- the v3.0 layout

def test_layout_matches_lerobot_v3(tmp_path):
    """The same frames written by lerobot_v3.py (LeRobot 0.4's layout) and exported: the same files, the same
    info.json fields and feature specs, the same parquet schemas and stats."""
    lengths = [8, 6]
    src = write_dexdata(tmp_path / "src", lengths, extras=False, stored=(0, 1))
    reader = DexdataReader(src)
    frames = []
    for e in range(2):
        table = reader.table(e)
        imgs = {c: all_frames(reader, e, c) for c in CAMS}
        frames.append([{"images": {c: imgs[c][t] for c in CAMS}, "state": table.state[t], "action": table.action[t],
                        "task": table.prompts[t], "next.reward": np.float32(t / 4)} for t in range(lengths[e])])
    ref = write_lerobot_v3(tmp_path / "ref", frames, codec="h264", gop=8, crf=20, robot_type="koch",
                           state_names=STATE_NAMES, action_names=STATE_NAMES, fps=FPS)
    # the same extra feature in the Dexdata source
    for e in range(2):
        path = reader.episodes[e].jsonl
        lines = [json.loads(ln) for ln in path.read_text().splitlines()]
        path.write_text("".join(json.dumps({**ln, "next.reward": t / 4}) + "\n" for t, ln in enumerate(lines)))
    (src / "meta.json").write_text(json.dumps({**json.loads((src / "meta.json").read_text()),
                                               "action_names": STATE_NAMES}))
    rep = export_lerobot(src, tmp_path / "out", progress=False)
    assert rep.videos_copied == 4
    out = tmp_path / "out"

    def files(root: Path) -> set[str]:
        return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}
    assert files(out) == files(ref.root)

    a, b = (json.loads((r / "meta" / "info.json").read_text()) for r in (out, ref.root))
    assert a.keys() == b.keys()
    for k in a:
        if k != "features":
            assert a[k] == b[k], k
    assert list(a["features"]) == list(b["features"])
    for k, fa in a["features"].items():
        fb = b["features"][k]
        assert fa.keys() == fb.keys(), k
        assert {f: fa[f] for f in ("dtype", "shape", "names")} == {f: fb[f] for f in ("dtype", "shape", "names")}, k
        if "info" in fa:
            assert fa["info"] == fb["info"], k

    for rel in (DATA_PATH.format(chunk_index=0, file_index=0), EPISODES_PATH):
        sa, sb = pq.read_schema(out / rel), pq.read_schema(ref.root / rel)
        assert sorted(zip(sa.names, map(str, sa.types))) == sorted(zip(sb.names, map(str, sb.types))), rel
    ta, tb = pq.read_table(out / "meta" / "tasks.parquet"), pq.read_table(ref.root / "meta" / "tasks.parquet")
    assert ta.column_names == tb.column_names and ta.to_pylist() == tb.to_pylist()
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (out, ref.root))
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].keys() == sb[k].keys(), k
        for s in sa[k]:
            assert np.shape(sa[k][s]) == np.shape(sb[k][s]), (k, s)
        if not k.startswith(IMAGE_PREFIX):  # the same values (images: the helper's are of the raw frames)
            for s in ("min", "max", "mean", "count"):
                np.testing.assert_allclose(sa[k][s], sb[k][s], rtol=1e-6, err_msg=f"{k} {s}")
    rows_a, rows_b = episode_rows(out), episode_rows(ref.root)
    for ra, rb in zip(rows_a, rows_b):
        for col in ra:
            if not col.startswith("stats/"):
                assert ra[col] == pytest.approx(rb[col]), col


# ---------------------------------------------------------------------------------------------- re-encoding

def _image_episode(root: Path, like: int, name: str) -> None:
    """An episode whose views are PNG files (``{"type": "image"}``), with the frames of episode ``like``."""
    reader = DexdataReader(root, write_cache=False)
    table = reader.table(like)
    imgs = {c: all_frames(reader, like, c) for c in CAMS}
    lines = []
    for t, line in enumerate(json.loads(ln) for ln in table.path.read_text().splitlines()):
        for cam in reader.meta.cameras:
            url = f"{cam.name}/{name}/{t:06d}.png"
            (root / VIDEO_DIR / url).parent.mkdir(parents=True, exist_ok=True)
            (root / VIDEO_DIR / url).write_bytes(encode_png(imgs[cam.name][t]))
            line[cam.key] = {"type": "image", "url": url}
        lines.append(json.dumps(line))
    (root / "jsonl" / f"{name}.jsonl").write_text("\n".join(lines) + "\n")


def _reversed_episode(root: Path, like: int, name: str) -> None:
    """An episode that plays episode ``like``'s videos backwards (frame_idx n-1 .. 0 of its files)."""
    reader = DexdataReader(root, write_cache=False)
    table = reader.table(like)
    lines = [json.loads(ln) for ln in table.path.read_text().splitlines()]
    n = len(lines)
    for t, line in enumerate(lines):
        for cam in reader.meta.cameras:
            line[cam.key]["frame_idx"] = n - 1 - t
    (root / "jsonl" / f"{name}.jsonl").write_text("".join(json.dumps(ln) + "\n" for ln in lines))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """ep_000000, ep_000001 (H.264, copied), ep_000002 (PNG files), ep_000003 (episode 0 played backwards),
    ep_000004 and ep_000005 (AV1, appended with other video settings: copied into a new file)."""
    root = tmp_path_factory.mktemp("mixed") / "src"
    write_dexdata(root, [10, 8], extras=False)
    _image_episode(root, 1, "ep_000002")
    _reversed_episode(root, 0, "ep_000003")
    write_dexdata(root, [6, 7], extras=False, first=4, video=VideoSettings(codec="av1", crf=30, gop=3))
    dst = tmp_path_factory.mktemp("mixed") / "out"
    rep = export_lerobot(root, dst, progress=False)
    back = tmp_path_factory.mktemp("mixed") / "back"
    return root, rep, dst, convert_lerobot(dst, back, progress=False), back


def test_mixed_report_names_what_was_reencoded(mixed):
    _root, rep, _dst, _rep2, _back = mixed
    assert (rep.episodes, rep.videos_copied, rep.videos_reencoded) == (6, 8, 4)
    assert sorted(rep.reencoded) == sorted(
        [f"ep_000002/{c}: stored as image files" for c in CAMS]
        + [f"ep_000003/{c}: its frames are not one video's frames 0..N-1 in order" for c in CAMS])


def test_mixed_files_follow_the_streams(mixed):
    """AV1 episodes cannot share the H.264 file: they start a new one; every episode starts on a keyframe."""
    _root, _rep, dst, _rep2, _back = mixed
    rows = episode_rows(dst)
    key = IMAGE_PREFIX + "cam_high"
    files = [row[f"videos/{key}/file_index"] for row in rows]
    assert files[0] == files[1] and files[4] == files[5] and files[4] > files[1]
    assert files == sorted(files)
    for f in set(files):
        path = dst / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=f)
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            key_pts = {p.pts for p in c.demux(s) if p.size and p.is_keyframe}
            tb = float(s.time_base)
        for row in rows:
            if row[f"videos/{key}/file_index"] == f:
                assert round(row[f"videos/{key}/from_timestamp"] / tb) in key_pts
        with av.open(str(path)) as c:
            codec = c.streams.video[0].codec_context.codec.canonical_name
        assert codec == ("av1" if f == files[4] else "h264")


def test_mixed_round_trip(mixed):
    root, _rep, _dst, rep2, back = mixed
    assert (rep2.episodes, rep2.videos_copied, rep2.videos_reencoded) == (6, 12, 0)  # all start on keyframes
    src, dst = DexdataReader(root), DexdataReader(back)
    assert [e.name for e in src.episodes] == [f"ep_{i:06d}" for i in range(6)]
    assert_arrays_exact(src, dst)
    for e in range(6):
        for cam in CAMS:
            got, want = all_frames(dst, e, cam), all_frames(src, e, cam)
            if e in (2, 3):  # re-encoded: within the codec's tolerance
                assert mean_abs_error(got, want) < TOLERANCE, (e, cam)
            else:  # copied: bit-exact
                assert all(np.array_equal(g, w) for g, w in zip(got, want)), (e, cam)
    # the reversed episode really is episode 0 backwards
    assert mean_abs_error(all_frames(dst, 3, "cam_high"), all_frames(src, 0, "cam_high")[::-1]) < TOLERANCE


def test_bframes_are_copied(tmp_path):
    src = write_dexdata(tmp_path / "src", [9, 11], extras=False, video=VideoSettings(bframes=2))
    rep = export_lerobot(src, tmp_path / "out", progress=False)
    assert (rep.videos_copied, rep.videos_reencoded) == (4, 0)
    rep2 = convert_lerobot(tmp_path / "out", tmp_path / "back", progress=False)
    assert rep2.videos_copied == 4
    a, b = DexdataReader(src), DexdataReader(tmp_path / "back")
    assert_arrays_exact(a, b)
    for e in range(2):
        for cam in CAMS:
            assert all(np.array_equal(g, w) for g, w in zip(all_frames(b, e, cam), all_frames(a, e, cam)))


def test_files_split_at_the_size_limit(source, tmp_path):
    """With tiny size limits every episode gets its own data, episodes and video file (file-000 .. file-002)."""
    dst = tmp_path / "out"
    export_lerobot(source, dst, progress=False, data_file_mb=1e-6, video_file_mb=1e-6)
    for f in range(3):
        assert (dst / DATA_PATH.format(chunk_index=0, file_index=f)).exists()
        assert (dst / EPISODES_PATH.replace("file-000", f"file-{f:03d}")).exists()
        for cam in CAMS:
            assert (dst / VIDEO_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=0, file_index=f)).exists()
    rows = episode_rows(dst)
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert [r["meta/episodes/file_index"] for r in rows] == [0, 1, 2]
    assert all(r[f"videos/{IMAGE_PREFIX}cam_wrist/from_timestamp"] == 0 for r in rows)
    rep = convert_lerobot(dst, tmp_path / "back", progress=False)
    assert rep.videos_copied == 6
    assert_arrays_exact(DexdataReader(source), DexdataReader(tmp_path / "back"))


# ---------------------------------------------------------------------------------------------- bad input

def _not_a_folder(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    return tmp_path / "nowhere", tmp_path / "out", "no such dataset folder"


def _not_dexdata(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("hello")
    return tmp_path / "other", tmp_path / "out", "not a Dexdata dataset"


def _no_meta(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    shutil.copytree(source, tmp_path / "src")
    (tmp_path / "src" / "meta.json").unlink()
    return tmp_path / "src" / "meta.json", tmp_path / "out", "the frame rate is unknown"


def _dest_not_empty(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    return tmp_path / "out", tmp_path / "out", "exists and is not empty"


def _dest_a_file(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    (tmp_path / "out").write_text("mine")
    return tmp_path / "out", tmp_path / "out", "exists and is not a folder"


def _cameras_differ(tmp_path: Path, source: Path) -> tuple[Path, Path, str]:
    """Episode 1's lines lose their cam_wrist view."""
    shutil.copytree(source, tmp_path / "src")
    path = tmp_path / "src" / "jsonl" / "ep_000001.jsonl"
    lines = [json.loads(ln) for ln in path.read_text().splitlines()]
    path.write_text("".join(json.dumps({k: v for k, v in ln.items() if k != "images_2"}) + "\n" for ln in lines))
    return path, tmp_path / "out", "a LeRobot dataset has the same cameras in every episode"


BAD = {"not-a-folder": _not_a_folder, "not-dexdata": _not_dexdata, "no-meta": _no_meta,
       "dest-not-empty": _dest_not_empty, "dest-a-file": _dest_a_file, "cameras-differ": _cameras_differ}


def _where(case: str, tmp_path: Path, source: Path) -> tuple[list[str], Path, str]:
    fault, dst, message = BAD[case](tmp_path, source)
    src = {"not-a-folder": fault, "not-dexdata": fault}.get(case)
    if src is None:
        src = tmp_path / "src" if (tmp_path / "src").exists() else source
    return [str(src), str(dst)], fault, message


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_error_naming_the_file(tmp_path, source, case):
    (src, dst), fault, message = _where(case, tmp_path, source)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(DexdataError) as exc:
        export_lerobot(src, dst, progress=False)
    assert exc.value.where == str(fault)
    assert message in exc.value.message
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no temporary folder left


@pytest.mark.parametrize("case", list(BAD))
def test_cli_bad_input(tmp_path, source, capsys, case):
    args, fault, message = _where(case, tmp_path, source)
    assert main(["data", "export", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {fault}: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_failure_midway_leaves_nothing(source, tmp_path):
    """A video that cannot be read (the last episode's) fails the export; no half dataset, no temporary folder."""
    shutil.copytree(source, tmp_path / "src")
    bad = tmp_path / "src" / VIDEO_DIR / "cam_wrist" / "ep_000002.mp4"
    bad.write_bytes(bad.read_bytes()[:100])
    (tmp_path / "out").mkdir()  # an empty destination is fine, and stays empty
    with pytest.raises(DexdataError) as exc:
        export_lerobot(tmp_path / "src", tmp_path / "out", progress=False)
    assert exc.value.where == str(bad)
    assert list((tmp_path / "out").iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "src"]


# ---------------------------------------------------------------------------------------------- CLI

def test_cli_export(source, tmp_path, capsys):
    dst = tmp_path / "out"
    assert main(["data", "export", str(source), str(dst)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"exported 3 episodes ({sum(LENGTHS)} frames) to {dst}: 6 videos copied as they were, 0 re-encoded"
    assert any("1 episodes store none" in ln for ln in out)
    assert any(ln.startswith("  left out: ") and "'sim'" in ln for ln in out)
    assert (dst / "meta" / "info.json").exists()


def test_cli_export_reencode_settings(mixed, tmp_path, capsys):
    root = mixed[0]
    dst = tmp_path / "out"
    assert main(["data", "export", str(root), str(dst), "--codec", "h264", "--gop", "2"]) == 0
    out = capsys.readouterr().out
    assert "8 videos copied as they were, 4 re-encoded" in out
    assert "re-encoded ep_000002/cam_high: stored as image files" in out
    rows = episode_rows(dst)
    key = IMAGE_PREFIX + "cam_high"
    path = dst / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=rows[2][f"videos/{key}/file_index"])
    with av.open(str(path)) as c:
        keys = [p.is_keyframe for p in c.demux(video=0) if p.size]
    a = round(rows[2][f"videos/{key}/from_timestamp"] * FPS)
    assert keys[a: a + 8] == [i % 2 == 0 for i in range(8)]  # --gop 2


def test_cli_help_explains(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "export", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "LeRobot dataset (v3.0 layout)" in text and "copied packet by packet" in text and "re-encoded" in text


# ---------------------------------------------------------------------------------------------- real LeRobot

LEROBOT_SCRIPT = textwrap.dedent('''
    import sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, frames_file = sys.argv[1], sys.argv[2]
    z = np.load(frames_file)
    ds = LeRobotDataset(repo_id="local/exported", root=root)
    assert ds.num_episodes == len(z["lengths"]), ds.num_episodes
    assert len(ds) == int(z["lengths"].sum()), len(ds)
    assert ds.fps == 10 and ds.meta.robot_type == "koch"
    cams = ["observation.images.cam_high", "observation.images.cam_wrist"]
    assert ds.meta.video_keys == cams, ds.meta.video_keys
    worst = 0.0
    for i in range(len(ds)):
        item = ds[i]
        state = item["observation.state"].numpy()
        action = item["action"].numpy()
        assert np.array_equal(state.view(np.uint32), z["state"][i].view(np.uint32)), i
        assert np.array_equal(action.view(np.uint32), z["action"][i].view(np.uint32)), i
        assert item["task"] == str(z["task"][i]), (item["task"], z["task"][i])
        assert int(item["episode_index"]) == int(z["episode"][i]) and int(item["frame_index"]) == int(z["frame"][i])
        assert float(item["reward"]) == float(z["reward"][i])
        for cam, name in zip(cams, ("cam_high", "cam_wrist")):
            img = item[cam].numpy()  # C, H, W float in [0, 1]
            want = z[name][i].astype(np.float64) / 255.0
            worst = max(worst, float(np.abs(img.transpose(1, 2, 0) - want).mean()))
    sub = LeRobotDataset(repo_id="local/exported", root=root, episodes=[1])
    assert len(sub) == int(z["lengths"][1]), len(sub)
    assert int(sub[0]["index"]) == int(z["lengths"][0])
    print("LEROBOT READ", len(ds), "worst", worst)
''')


@pytest.mark.slow
def test_export_read_by_real_lerobot(source, exported, tmp_path):
    python = os.environ.get("DEXVLA_LEROBOT_PYTHON")
    if not python:
        pytest.skip("set DEXVLA_LEROBOT_PYTHON to a python with lerobot installed to run this test")
    if not Path(python).exists():
        pytest.skip(f"DEXVLA_LEROBOT_PYTHON={python} does not exist")
    _rep, dst = exported
    reader = DexdataReader(source)
    cols: dict[str, list] = {k: [] for k in ("state", "action", "task", "episode", "frame", "reward", *CAMS)}
    for e in range(reader.num_episodes):
        table = reader.table(e)
        for t in range(len(table)):
            cols["state"].append(table.state[t])
            cols["action"].append(table.action[t])
            cols["task"].append(table.prompts[t])
            cols["episode"].append(e)
            cols["frame"].append(t)
            cols["reward"].append(np.float32(table.line(t)["reward"]))
        for cam in CAMS:
            cols[cam] += all_frames(reader, e, cam)
    frames_file = tmp_path / "frames.npz"
    np.savez(frames_file, lengths=np.array(LENGTHS), **{k: np.stack(v) if k != "task" else np.array(v)
                                                         for k, v in cols.items()})
    (tmp_path / "read.py").write_text(LEROBOT_SCRIPT)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot")}
    copy = tmp_path / "lerobot"  # LeRobot may write caches beside the data: give it its own copy
    shutil.copytree(dst, copy)
    proc = subprocess.run([python, str(tmp_path / "read.py"), str(copy), str(frames_file)], env=env,
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("LEROBOT READ"))
    assert line.split()[2] == str(sum(LENGTHS))
    assert float(line.split()[4]) < TOLERANCE / 255  # the same pixels but for the decoders' colour conversion
