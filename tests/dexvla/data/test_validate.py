"""``dexvla data validate``: a clean dataset passes; a corpus of broken datasets each yields its own message.

Every fault below breaks a fresh copy of one small valid dataset (built once per module by the real
writer) in exactly one way. For each fault the validator must report a problem whose message holds a
fault-specific substring, at the right ``path:line``; the CLI must exit 1, print ``path:line: message``
lines and no traceback; and nothing under the dataset may change (validation writes and deletes nothing).

Breakers that edit jsonl files or meta.json rebuild the index cache afterwards, so that each fault is
reported on its own and not also as a stale cache; the cache faults break the cache deliberately.

Faults that once crashed the validator (huge numbers, over-long names, folders where files belong, deep
nesting, a non-picture "image") are at the end of this module.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import wave
from pathlib import Path
from typing import Any, Callable, NamedTuple

import av
import pytest

from dexvla.cli import main
from dexvla.data.index import build_cache
from dexvla.data.meta import VideoSettings, write_json_atomic
from dexvla.data.validate import validate

from .helpers import make_dataset, tree_snapshot

REPO = Path(__file__).resolve().parents[3]
EP1 = "jsonl/ep_000001.jsonl"
EP2 = "jsonl/ep_000002.jsonl"
CACHE = "jsonl/index_cache.json"
META = "meta.json"
EPISODES = "episodes.jsonl"
LENGTH = 12  # frames per episode
PROBLEM_LINE = re.compile(r"^(?P<path>.+):(?P<line>\d+): (?P<message>.+)$")


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """2 episodes x 12 frames, 2 views of 32x48, stored 7-D actions; h264 with gop 10."""
    return make_dataset(tmp_path_factory.mktemp("valid") / "ds", episodes=2, length=LENGTH, size=(32, 48),
                        store_actions=True)


@pytest.fixture
def ds(base, tmp_path) -> Path:
    """A fresh copy of the valid dataset, to break."""
    root = tmp_path / "ds"
    shutil.copytree(base, root, symlinks=True)
    return root


# ------------------------------------------------------------------------------------------- editing helpers

def refresh_cache(root: Path) -> None:
    """Rewrite jsonl/index_cache.json so that it matches the files (isolates the fault under test)."""
    if not (root / "jsonl").is_dir():
        return
    try:
        meta_json = json.loads((root / META).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta_json = None
    if not isinstance(meta_json, dict):
        meta_json = None
    write_json_atomic(root / CACHE, build_cache(root, meta_json))


def read_records(root: Path, rel: str) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in (root / rel).read_text(encoding="utf-8").splitlines()]


def write_lines(root: Path, rel: str, lines: list[dict | str | bytes]) -> None:
    """Write jsonl lines (dicts are dumped with Python's json, which writes NaN/Infinity as raw tokens)."""
    out = []
    for ln in lines:
        if isinstance(ln, dict):
            ln = json.dumps(ln)
        out.append(ln if isinstance(ln, bytes) else ln.encode("utf-8"))
    (root / rel).write_bytes(b"\n".join(out) + b"\n")
    refresh_cache(root)


def edit_line(root: Path, rel: str, lineno: int, fn: Callable[[dict], Any]) -> None:
    """Let ``fn`` change the record of line ``lineno`` (1-based) in place."""
    recs = read_records(root, rel)
    fn(recs[lineno - 1])
    write_lines(root, rel, recs)


def rewrite_line(root: Path, rel: str, lineno: int, fn: Callable[[dict], str | bytes]) -> None:
    """Replace line ``lineno`` (1-based) with the raw text ``fn`` makes of its record."""
    recs: list = read_records(root, rel)
    recs[lineno - 1] = fn(recs[lineno - 1])
    write_lines(root, rel, recs)


def edit_every_line(root: Path, rel: str, fn: Callable[[dict], None]) -> None:
    recs = read_records(root, rel)
    for rec in recs:
        fn(rec)
    write_lines(root, rel, recs)


def edit_meta(root: Path, fn: Callable[[dict], Any]) -> None:
    meta = json.loads((root / META).read_text(encoding="utf-8"))
    out = fn(meta)
    (root / META).write_text(json.dumps(out if out is not None else meta), encoding="utf-8")
    refresh_cache(root)


def packets(path: Path) -> list[tuple[int, int, int, bool]]:
    """(pts, byte offset, size, keyframe) of every packet of the first video stream, in presentation order."""
    with av.open(str(path)) as c:
        out = [(p.pts, p.pos, p.size, p.is_keyframe) for p in c.demux(video=0) if p.size]
    return sorted(out)


def break_nal_size(path: Path, frame: int) -> None:
    """Overwrite the 4-byte NAL length prefix of frame ``frame``'s packet: the decoder rejects that packet."""
    _pts, pos, _size, _key = packets(path)[frame]
    data = bytearray(path.read_bytes())
    data[pos: pos + 4] = b"\xff\xff\xff\xff"
    path.write_bytes(bytes(data))


def bump_mtime(path: Path) -> None:
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))


# ------------------------------------------------------------------------------------------------- the corpus

class Fault(NamedTuple):
    id: str
    breaker: Callable[[Path], None]
    expected: str  # substring of the expected problem's message
    path: str  # where it is reported, relative to the dataset ("" = the dataset folder itself)
    line: int


FAULTS: list[Fault] = []


def fault(expected: str, path: str, line: int):
    def register(fn: Callable[[Path], None]) -> Callable[[Path], None]:
        FAULTS.append(Fault(fn.__name__, fn, expected, path, line))
        return fn
    return register


# --- a line as a whole

@fault("invalid JSON: ", EP2, 5)
def invalid_json(root):
    """A line cut off in the middle of an object."""
    rewrite_line(root, EP2, 5, lambda r: json.dumps(r)[:40])


@fault("a line must be a JSON object, got list", EP2, 5)
def line_is_array(root):
    """A line that is valid JSON but an array, not an object."""
    rewrite_line(root, EP2, 5, lambda r: json.dumps([r["state"], r["prompt"]]))


@fault("not UTF-8 text", EP2, 7)
def non_utf8(root):
    """A line holding bytes that are not UTF-8."""
    rewrite_line(root, EP2, 7, lambda r: json.dumps(r).encode()[:-1] + b', "note": "caf\xe9 \xff"}')


@fault("empty episode: no lines", EP2, 0)
def empty_episode(root):
    """An episode file of 0 bytes."""
    (root / EP2).write_bytes(b"")
    refresh_cache(root)


# --- required keys and their types

@fault("missing 'prompt'", EP2, 5)
def missing_prompt(root):
    """A line without a prompt."""
    edit_line(root, EP2, 5, lambda r: r.pop("prompt"))


@fault("prompt must be a string, got 7", EP2, 5)
def prompt_not_string(root):
    """A prompt that is a number."""
    edit_line(root, EP2, 5, lambda r: r.update(prompt=7))


@fault("missing 'state' (required on robot lines)", EP2, 5)
def missing_state(root):
    """A robot line (is_robot true) without a state."""
    edit_line(root, EP2, 5, lambda r: r.pop("state"))


@fault("state must be a list of numbers, holds 'x'", EP2, 5)
def state_holds_string(root):
    """A state list with a string in it."""
    edit_line(root, EP2, 5, lambda r: r["state"].__setitem__(2, "x"))


@fault("state must be a list of numbers, got str", EP2, 5)
def state_not_list(root):
    """A state that is a string, not a list."""
    edit_line(root, EP2, 5, lambda r: r.update(state="0.1 0.2 0.3"))


@fault("is_robot must be true or false, got 'yes'", EP2, 5)
def is_robot_not_bool(root):
    """is_robot given as a string."""
    edit_line(root, EP2, 5, lambda r: r.update(is_robot="yes"))


# --- finite numbers (Python's json writes and reads the raw tokens NaN / Infinity)

@fault("state holds a non-finite value (nan)", EP2, 6)
def state_nan(root):
    """The raw token NaN in a state."""
    edit_line(root, EP2, 6, lambda r: r["state"].__setitem__(0, float("nan")))
    assert b"[NaN," in (root / EP2).read_bytes()


@fault("action holds a non-finite value (inf)", EP2, 6)
def action_infinity(root):
    """The raw token Infinity in an action."""
    edit_line(root, EP2, 6, lambda r: r["action"].__setitem__(3, float("inf")))
    assert b"Infinity" in (root / EP2).read_bytes()


# --- consistency across an episode

@fault("state has 6 values, line 1 has 7", EP2, 5)
def state_dim_changes(root):
    """The state loses a dim in the middle of the episode."""
    edit_line(root, EP2, 5, lambda r: r["state"].pop())


@fault("lacks 'action' unlike line 1", EP2, 5)
def action_missing_on_one_line(root):
    """Every line stores an action but one."""
    edit_line(root, EP2, 5, lambda r: r.pop("action"))


@fault("has 'action' unlike line 1", EP2, 8)
def action_on_one_line_only(root):
    """No line stores an action but one."""
    recs = read_records(root, EP2)
    for i, r in enumerate(recs):
        if i != 7:
            r.pop("action")
    write_lines(root, EP2, recs)


@fault("action has 8 values, line 1 has 7", EP2, 5)
def action_dim_changes(root):
    """One action with an extra dim."""
    edit_line(root, EP2, 5, lambda r: r["action"].append(0.0))


@fault("differ from line 1's", EP2, 5)
def media_keys_differ(root):
    """One line with an extra (well-formed) view."""
    edit_line(root, EP2, 5, lambda r: r.update(images_3=dict(r["images_1"])))


@fault("images_1.type is 'image', earlier lines use 'video'", EP2, 5)
def media_type_changes(root):
    """A view that switches from video to image in the middle of an episode."""
    edit_line(root, EP2, 5, lambda r: r.update(images_1={"type": "image", "url": r["images_1"]["url"]}))


@fault("no 'action' and no 'state' to derive actions from", EP2, 1)
def no_state_no_action(root):
    """A non-robot episode with neither states nor actions."""
    def strip(r):
        r.pop("state")
        r.pop("action")
        r["is_robot"] = False
    edit_every_line(root, EP2, strip)


# --- media entries

@fault("images_1 must be an object with type and url, got str", EP2, 5)
def media_entry_not_object(root):
    """A view given as a bare url string."""
    edit_line(root, EP2, 5, lambda r: r.update(images_1=r["images_1"]["url"]))


@fault("images_1.type must be 'video' or 'image', got 'audio'", EP2, 5)
def unknown_media_type(root):
    """A media entry of an unknown type."""
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(type="audio"))


@fault("images_2.frame_idx must be a non-negative integer, got None", EP2, 5)
def missing_frame_idx(root):
    """A video entry without frame_idx."""
    edit_line(root, EP2, 5, lambda r: r["images_2"].pop("frame_idx"))


@fault("images_2.frame_idx must be a non-negative integer, got -1", EP2, 5)
def negative_frame_idx(root):
    """frame_idx -1."""
    edit_line(root, EP2, 5, lambda r: r["images_2"].update(frame_idx=-1))


@fault("images_2.frame_idx 40 is out of range: video/cam_wrist/ep_000002.mp4 has 12 frames", EP2, 5)
def frame_idx_beyond_video(root):
    """frame_idx past the end of the (12-frame) video."""
    edit_line(root, EP2, 5, lambda r: r["images_2"].update(frame_idx=40))


@fault("climbs out with '..'", EP2, 5)
def url_dotdot(root):
    """A url that climbs out of video/ with '..'."""
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url="cam_high/../../meta.json"))


@fault("is absolute; urls are relative to video/", EP2, 5)
def url_absolute(root):
    """An absolute url (to the right file, even)."""
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url=str(root / "video/cam_high/ep_000002.mp4")))


@fault("holds a backslash or NUL", EP2, 5)
def url_backslash(root):
    """A Windows-style url."""
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url="cam_high\\ep_000002.mp4"))


@fault("url must be a non-empty string, got ''", EP2, 5)
def url_empty(root):
    """An empty url."""
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url=""))


@fault("(through a symlink) to", EP2, 5)
def url_through_symlink_out(root):
    """A url through video/elsewhere, a symlink to a folder outside the dataset holding a real mp4."""
    outside = root.parent / "outside"
    outside.mkdir()
    shutil.copy(root / "video/cam_high/ep_000002.mp4", outside / "ep_000002.mp4")
    (root / "video/elsewhere").symlink_to(outside, target_is_directory=True)
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url="elsewhere/ep_000002.mp4"))


# --- the episode against meta.json

@fault("state has 8 values, meta.json says state_dim 7", EP2, 1)
def state_dim_vs_meta(root):
    """An episode whose (consistent) states have 8 values; meta.json says 7."""
    edit_every_line(root, EP2, lambda r: r["state"].append(0.0))


@fault("action has 6 values, meta.json says action_dim 7", EP2, 1)
def action_dim_vs_meta(root):
    """An episode whose (consistent) actions have 6 values; meta.json says 7."""
    edit_every_line(root, EP2, lambda r: r["action"].pop())


@fault("has ['images_3'], which meta.json does not list", EP2, 1)
def view_not_in_meta(root):
    """Every line carries images_3, a view meta.json does not know."""
    edit_every_line(root, EP2, lambda r: r.update(images_3=dict(r["images_1"])))


@fault("lacks ['images_2'], which meta.json lists", EP2, 1)
def view_missing_vs_meta(root):
    """No line of an episode carries images_2, which meta.json lists."""
    edit_every_line(root, EP2, lambda r: r.pop("images_2"))


@fault("images_2: video/cam_wrist/ep_000001.mp4 is 48x32, meta.json says 48x64", EP1, 1)
def resolution_vs_meta(root):
    """meta.json says cam_wrist is 48x64; its videos are 48x32."""
    edit_meta(root, lambda m: m["cameras"][1].update(height=64))


@fault("depths_1: video/cam_high_depth/ep_000001.mp4 has pixel format yuv420p; depth videos are gray16le",
       EP1, 1)
def depth_is_rgb(root):
    """cam_high gets a depth view (depths_1) whose videos are copies of the RGB ones."""
    edit_meta(root, lambda m: m["cameras"][0].update(depth=True))
    (root / "video/cam_high_depth").mkdir()
    for ep in ("ep_000001", "ep_000002"):
        shutil.copy(root / f"video/cam_high/{ep}.mp4", root / f"video/cam_high_depth/{ep}.mp4")
        edit_every_line(root, f"jsonl/{ep}.jsonl", lambda r, ep=ep: r.update(
            depths_1=dict(r["images_1"], url=f"cam_high_depth/{ep}.mp4")))


# --- referenced files

@fault("images_2: video/cam_wrist/ep_000002.mp4 does not exist", EP2, 1)
def missing_video(root):
    """A referenced video is gone."""
    (root / "video/cam_wrist/ep_000002.mp4").unlink()


@fault("images_1: video/cam_high/ep_000001.mp4 is not a readable video", EP1, 1)
def garbage_video(root):
    """A video overwritten with garbage bytes."""
    (root / "video/cam_high/ep_000001.mp4").write_bytes(b"this is not an mp4 " * 50)


@fault("images_2: video/cam_wrist/ep_000001.mp4 fails to decode", EP1, 1)
def last_frame_undecodable(root):
    """The packet of the highest referenced frame (11) is damaged: the video opens, that frame does not decode."""
    break_nal_size(root / "video/cam_wrist/ep_000001.mp4", LENGTH - 1)


@fault("is not a readable image", EP2, 1)
def unreadable_image(root):
    """A view stored as a still image whose file is not an image."""
    (root / "video/cam_high/still.png").write_text("not a png")
    edit_every_line(root, EP2, lambda r: r.update(images_1={"type": "image", "url": "cam_high/still.png"}))


# --- meta.json

@fault("metadata is not valid JSON: ", META, 1)
def meta_invalid_json(root):
    """meta.json cut off half way."""
    text = (root / META).read_text()
    (root / META).write_text(text[: len(text) // 2])
    refresh_cache(root)


@fault("must hold a JSON object", META, 1)
def meta_not_object(root):
    """meta.json holds a JSON array."""
    edit_meta(root, lambda m: [m])


@fault("fps must be a positive number, got -10", META, 1)
def meta_fps_negative(root):
    """A negative fps."""
    edit_meta(root, lambda m: m.update(fps=-10))


@fault("non_delta_dims holds 9, outside the action's 7 dims", META, 1)
def meta_non_delta_dim_out_of_range(root):
    """A non-delta dim past the action's dims."""
    edit_meta(root, lambda m: m.update(non_delta_dims=[9]))


@fault("format version 2 is not supported", META, 1)
def meta_future_version(root):
    """A format version this reader does not know."""
    edit_meta(root, lambda m: m.update(version=2))


@fault("cameras[0]: unknown field 'focal_length'; the fields of a camera are name, height, width, key, depth, "
       "depth_scale", META, 1)
def meta_unknown_camera_field(root):
    """A camera entry with a field a camera does not have."""
    edit_meta(root, lambda m: m["cameras"][0].update(focal_length=3.0))


@fault("cameras[1]: unknown field 'size'", META, 1)
def meta_camera_size_guessed(root):
    """A camera's resolution guessed as one 'size' field (a user's first guess)."""
    edit_meta(root, lambda m: m["cameras"][1].update(size=[64, 48]))


@fault("cameras[0] must be an object such as {\"name\": \"front\", \"height\": 224, \"width\": 224}, got \"cam_high\"",
       META, 1)
def meta_cameras_as_names(root):
    """Cameras given as plain names."""
    edit_meta(root, lambda m: m.update(cameras=[c["name"] for c in m["cameras"]]))


@fault("cameras[0]: missing 'width' (an integer, pixels)", META, 1)
def meta_camera_without_width(root):
    """A camera without its width."""
    edit_meta(root, lambda m: m["cameras"][0].pop("width") and None)


@fault("cameras[1].height must be an integer, pixels, got \"32\"", META, 1)
def meta_camera_height_string(root):
    """A camera height written as a string."""
    edit_meta(root, lambda m: m["cameras"][1].update(height="32"))


@fault("video: unknown field 'bitrate'; the fields of the video settings are codec, crf", META, 1)
def meta_video_unknown_field(root):
    """A video setting the writer does not have."""
    edit_meta(root, lambda m: m["video"].update(bitrate=2_000_000))


@fault("action_meaning must be one of absolute, delta, relative, command (what the stored actions are), got 'velocity'",
       META, 1)
def meta_unknown_action_meaning(root):
    """Actions declared with a word that is not a meaning."""
    edit_meta(root, lambda m: m.update(action_meaning="velocity"))


@fault("non_delta_dims must be a list of action dims (integers), got 6", META, 1)
def meta_non_delta_dims_not_a_list(root):
    """non_delta_dims given as one number."""
    edit_meta(root, lambda m: m.update(non_delta_dims=6))


# --- episodes.jsonl

@fault("duplicate record of episode 'ep_000002' (first at line 2)", EPISODES, 3)
def duplicate_episode_record(root):
    """ep_000002 recorded twice, as a writer before idempotent commits left it when killed at the rename of
    the episode's jsonl and run again."""
    last = (root / EPISODES).read_text(encoding="utf-8").splitlines()[-1]
    with open(root / EPISODES, "a", encoding="utf-8") as f:
        f.write(last + "\n")


# --- the index cache

@fault("corrupt: cache is not valid JSON", CACHE, 1)
def cache_garbage(root):
    """index_cache.json overwritten with garbage."""
    (root / CACHE).write_text("{not json at all")


@fault("corrupt: expected {'meta_data': {...}, 'data': {...}}", CACHE, 1)
def cache_wrong_shape(root):
    """index_cache.json holds valid JSON of the wrong shape."""
    (root / CACHE).write_text("[1, 2, 3]")


def cache_without_stats(root):
    """A Dexbotic-style cache without file stats."""
    cache = json.loads((root / CACHE).read_text())
    del cache["meta_data"]["file_stats"]
    (root / CACHE).write_text(json.dumps(cache))


def cache_stale_after_append(root):
    """A valid line appended to an episode after the cache was written."""
    with open(root / EP1, "ab") as f:
        f.write((root / EP1).read_bytes().splitlines(keepends=True)[-1])


def cache_stale_new_episode(root):
    """A (valid) episode file added after the cache was written."""
    shutil.copy(root / EP2, root / "jsonl/ep_000003.jsonl")


def cache_stale_meta(root):
    """meta.json rewritten with other content after the cache was written."""
    meta = json.loads((root / META).read_text())
    (root / META).write_text(json.dumps({**meta, "robot": "another"}))


@fault("corrupt: bad frame count for ep_000001.jsonl", CACHE, 1)
def cache_bad_count(root):
    """A negative frame count in the cache."""
    cache = json.loads((root / CACHE).read_text())
    cache["data"]["ep_000001.jsonl"] = -1
    (root / CACHE).write_text(json.dumps(cache))


@fault("corrupt: total_samples does not match the per-file counts", CACHE, 1)
def cache_total_mismatch(root):
    """total_samples disagrees with the per-file counts."""
    cache = json.loads((root / CACHE).read_text())
    cache["meta_data"]["total_samples"] += 5
    (root / CACHE).write_text(json.dumps(cache))


# --- layout

@fault("not a Dexdata dataset: no jsonl/ folder", "", 0)
def no_jsonl_folder(root):
    """The jsonl/ folder is gone."""
    shutil.rmtree(root / "jsonl")


@fault("no episode files (*.jsonl)", "jsonl", 0)
def no_episode_files(root):
    """jsonl/ holds no episode file (the cache is rebuilt to match)."""
    for p in (root / "jsonl").glob("*.jsonl"):
        p.unlink()
    refresh_cache(root)


# The CLI runs in a real subprocess for these; through dexvla.cli.main() for the rest.
SUBPROCESS = {"invalid_json", "url_through_symlink_out", "garbage_video", "meta_invalid_json"}


def where(root: Path, rel: str) -> str:
    return os.path.join(str(root), rel) if rel else str(root)


def run_cli(args: list[str], capsys, subprocess_: bool) -> tuple[int, str, str]:
    if subprocess_:
        r = subprocess.run([sys.executable, "-m", "dexvla", *args], cwd=REPO, capture_output=True, text=True,
                           timeout=120)
        return r.returncode, r.stdout, r.stderr
    capsys.readouterr()
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_corpus_is_large_and_its_messages_distinct():
    assert len(FAULTS) >= 22
    ids = [f.id for f in FAULTS]
    assert len(set(ids)) == len(ids)
    subs = [f.expected for f in FAULTS]
    assert len(set(subs)) == len(subs), "two faults expect the same message"
    for a in subs:
        for b in subs:
            assert a == b or a not in b, f"{a!r} would also match {b!r}"
    assert SUBPROCESS <= set(ids) and len(SUBPROCESS) >= 3


@pytest.mark.parametrize("f", FAULTS, ids=[f.id for f in FAULTS])
def test_fault_is_reported(ds, f: Fault, capsys):
    f.breaker(ds)
    before = tree_snapshot(ds)

    rep = validate(ds, progress=False)

    assert tree_snapshot(ds) == before, "validate() changed the dataset"
    assert not rep.ok
    msgs = [str(p) for p in rep.problems]
    hits = [p for p in rep.problems if f.expected in p.message]
    assert hits, f"no problem mentions {f.expected!r}; got {msgs}"
    assert [(p.path, p.line) for p in hits] == [(where(ds, f.path), f.line)], msgs
    # Its own message: no other fault's message shows up (the cache was rebuilt by the breakers).
    others = [g.id for g in FAULTS if g is not f and any(g.expected in p.message for p in rep.problems)]
    assert not others, f"also reads as {others}: {msgs}"

    rc, out, err = run_cli(["data", "validate", str(ds)], capsys, f.id in SUBPROCESS)
    assert tree_snapshot(ds) == before, "the CLI changed the dataset"
    assert rc == 1, (out, err)
    assert "Traceback" not in err and "Traceback" not in out
    lines = out.splitlines()
    assert lines and all(PROBLEM_LINE.match(ln) for ln in lines), out
    assert f"{where(ds, f.path)}:{f.line}: {hits[0].message}" in lines
    assert f"{len(rep.problems)} problem(s)" in err


# --------------------------------------------------------------------------------- faults sharing a message

def test_truncated_video_is_unreadable(ds):
    """An mp4 cut to half its size (the moov box at its end is lost) reads like garbage: unreadable."""
    path = ds / "video/cam_wrist/ep_000002.mp4"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)
    assert [(p.path, p.line) for p in rep.problems] == [(where(ds, EP2), 1)]
    assert "images_2: video/cam_wrist/ep_000002.mp4 is not a readable video" in rep.problems[0].message
    assert tree_snapshot(ds) == before


STALE = [(cache_without_stats, "stale: written by a tool that records no file stats"),
         (cache_stale_after_append, "stale: ep_000001.jsonl changed since the cache was written"),
         (cache_stale_new_episode, "stale: lists 2 episode files, jsonl/ holds 3"),
         (cache_stale_meta, "stale: meta.json changed since the cache was written")]


@pytest.mark.parametrize("breaker,expected", STALE, ids=[b.__name__ for b, _e in STALE])
def test_a_stale_cache_is_a_warning_not_a_problem(ds, breaker, expected, capsys):
    """The index cache is generated and rebuilt by readers: a stale one is a note (exit 0), not a fault."""
    breaker(ds)
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)
    assert rep.problems == []
    assert [str(w) for w in rep.warnings] == [f"{where(ds, CACHE)}:0: index cache is {expected}; readers rebuild it"]
    assert main(["data", "validate", str(ds)]) == 0
    assert capsys.readouterr().out == f"{where(ds, CACHE)}:0: warning: index cache is {expected}; readers rebuild it\n"
    assert tree_snapshot(ds) == before


@pytest.mark.parametrize("how", ["same_line_count", "mtime_only"])
def test_stale_cache_variants(ds, how):
    """Edits that keep the line count, or touch nothing but the mtime, still make the cache stale."""
    path = ds / EP2
    if how == "same_line_count":
        recs = read_records(ds, EP2)
        recs[3]["prompt"] += " carefully"
        path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    else:
        bump_mtime(path)
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)
    assert rep.problems == [] and [str(p) for p in rep.warnings] == [
        f"{where(ds, CACHE)}:0: index cache is stale: ep_000002.jsonl changed since the cache was written; "
        "readers rebuild it"]
    assert tree_snapshot(ds) == before


@pytest.mark.parametrize("how", ["identical_rewrite", "mtime_only"])
def test_meta_json_rewritten_with_the_same_content_keeps_the_cache_fresh(ds, how, capsys):
    """The cache copies meta.json: a rewrite with the same content (or a touch) is no change at all."""
    if how == "identical_rewrite":
        text = (ds / META).read_text()
        (ds / META).write_text(json.dumps(json.loads(text), indent=4))
    bump_mtime(ds / META)
    rep = validate(ds, progress=False)
    assert rep.problems == [] and rep.warnings == []
    assert main(["data", "validate", str(ds)]) == 0 and capsys.readouterr().out == ""


# ----------------------------------------------------------------------------------------- clean and quiet

def test_fresh_dataset_validates_clean(ds, capsys):
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)
    assert rep.problems == [] and rep.warnings == []
    assert (rep.episodes, rep.frames, rep.videos) == (2, 2 * LENGTH, 4)
    assert validate(ds, deep=True, progress=False).problems == []

    assert main(["data", "validate", str(ds)]) == 0
    out = capsys.readouterr()
    assert out.out == ""
    assert f"{ds}: OK (2 episodes, {2 * LENGTH} frames, 4 videos checked)" in out.err

    r = subprocess.run([sys.executable, "-m", "dexvla", "data", "validate", "--deep", str(ds)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout == "" and "OK" in r.stderr and "Traceback" not in r.stderr
    assert tree_snapshot(ds) == before


def test_validate_never_creates_the_index_cache(ds, capsys):
    (ds / CACHE).unlink()
    before = tree_snapshot(ds)
    assert validate(ds, progress=False).problems == []  # a missing cache is fine: readers build it
    assert main(["data", "validate", "--deep", str(ds)]) == 0
    assert not (ds / CACHE).exists()
    assert tree_snapshot(ds) == before


def test_warnings_are_not_problems(ds, capsys):
    """A leftover temporary file of an interrupted write is a warning: exit 0, and --no-warnings hides it."""
    tmp = ds / "jsonl/.ep_000003.jsonl.tmp-12345"
    tmp.write_text("{half a line")
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)
    assert rep.problems == []
    assert [(p.path, p.line) for p in rep.warnings] == [(str(tmp), 0)]
    assert main(["data", "validate", str(ds)]) == 0
    assert capsys.readouterr().out == f"{tmp}:0: warning: {rep.warnings[0].message}\n"
    assert main(["data", "validate", "--no-warnings", str(ds)]) == 0
    assert capsys.readouterr().out == ""
    assert tmp.exists() and tree_snapshot(ds) == before


def test_duplicate_episode_records_read_once_and_the_next_writer_drops_them(ds):
    from dexvla.data.reader import DexdataReader
    from dexvla.data.writer import DexdataWriter

    duplicate_episode_record(ds)
    assert len(read_records(ds, EPISODES)) == 3
    r = DexdataReader(ds, write_cache=False)
    assert [e.name for e in r.episodes] == ["ep_000001", "ep_000002"]
    assert list(r.meta.episodes) == ["ep_000001", "ep_000002"] and r.meta.episodes["ep_000002"]["seed"] == [0, 1]
    with DexdataWriter(ds, r.meta):  # opening a writer merges the repeats
        pass
    assert [x["episode"] for x in read_records(ds, EPISODES)] == ["ep_000001", "ep_000002"]
    rep = validate(ds, progress=False)
    assert rep.ok and not rep.warnings, [str(p) for p in rep.problems + rep.warnings]


def test_missing_dataset_folder(tmp_path, capsys):
    rep = validate(tmp_path / "nope", progress=False)
    assert [str(p) for p in rep.problems] == [f"{tmp_path / 'nope'}:0: no such dataset folder"]
    assert main(["data", "validate", str(tmp_path / "nope")]) == 1
    assert not (tmp_path / "nope").exists()


# ---------------------------------------------------------------------------------------------------- deep

def test_deep_finds_a_damaged_middle_frame(tmp_path, capsys):
    """With gop 2, a damaged packet in the middle of the video escapes the default check (which decodes the
    highest referenced frame) but not ``deep`` (which decodes every frame)."""
    root = make_dataset(tmp_path / "ds", episodes=1, length=LENGTH, size=(32, 48), video=VideoSettings(gop=2))
    video = root / "video/cam_high/ep_000001.mp4"
    table = packets(video)
    middle = next(i for i in range(LENGTH // 2 - 1, LENGTH) if not table[i][3])  # a non-key frame near the middle
    assert middle < LENGTH - 2  # not in the last GOP, which the default check decodes
    break_nal_size(video, middle)
    before = tree_snapshot(root)

    assert validate(root, progress=False).problems == []
    rep = validate(root, deep=True, progress=False)
    assert [(p.path, p.line) for p in rep.problems] == [(where(root, EP1), 1)]
    assert "images_1: video/cam_high/ep_000001.mp4 fails to decode" in rep.problems[0].message

    assert main(["data", "validate", "--deep", str(root)]) == 1
    out = capsys.readouterr()
    assert out.out == f"{rep.problems[0]}\n" and "Traceback" not in out.err
    assert tree_snapshot(root) == before


# --------------------------------------------------------------------------------------- unusual faults
# Faults that once crashed validate() (a traceback) or passed unnoticed; each must now be a problem at the
# right path and line.

def _huge_int_state(root):
    """The first state value written as a 401-digit integer (valid JSON; not a float64)."""
    rewrite_line(root, EP2, 5, lambda r: json.dumps(r).replace(
        f'"state": [{json.dumps(r["state"][0])}', '"state": [1' + "0" * 400, 1))


def _huge_frame_idx(root):
    edit_line(root, EP2, 5, lambda r: r["images_2"].update(frame_idx=10 ** 30))


def _overlong_url(root):
    edit_line(root, EP2, 5, lambda r: r["images_1"].update(url="cam_high/" + "a" * 300 + ".mp4"))


def _image_without_video_stream(root):
    with wave.open(str(root / "video/cam_high/still.wav"), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(8000)
        w.writeframes(b"\0\0" * 800)
    edit_every_line(root, EP2, lambda r: r.update(images_1={"type": "image", "url": "cam_high/still.wav"}))


def _meta_is_a_folder(root):
    (root / META).unlink()
    (root / META).mkdir()


def _cache_is_a_folder(root):
    (root / CACHE).unlink()
    (root / CACHE).mkdir()


def _deeply_nested_line(root):
    rewrite_line(root, EP2, 5, lambda r: "[" * 100_000 + "]" * 100_000)


GAPS = [
    pytest.param(_huge_int_state, EP2, 5, OverflowError, id="huge_integer_in_state"),
    pytest.param(_huge_frame_idx, EP2, 5, OverflowError, id="huge_frame_idx"),
    pytest.param(_overlong_url, EP2, 5, OSError, id="url_name_too_long"),
    pytest.param(_image_without_video_stream, EP2, 1, IndexError, id="image_file_without_video_stream"),
    pytest.param(_meta_is_a_folder, META, 1, OSError, id="meta_json_is_a_folder"),
    pytest.param(_cache_is_a_folder, CACHE, 1, OSError, id="index_cache_is_a_folder"),
    pytest.param(_deeply_nested_line, EP2, 5, RecursionError, id="deeply_nested_json_line"),
]


@pytest.mark.parametrize("breaker, path, line, crash", GAPS)
def test_unusual_faults_are_problems_not_crashes(ds, breaker, path, line, crash, capsys):
    breaker(ds)
    before = tree_snapshot(ds)
    rep = validate(ds, progress=False)  # once raised `crash`
    assert (where(ds, path), line) in [(p.path, p.line) for p in rep.problems]
    assert main(["data", "validate", str(ds)]) == 1
    assert "Traceback" not in capsys.readouterr().err
    assert tree_snapshot(ds) == before


def test_depth_view_sharing_an_rgb_video_is_checked_as_depth(tmp_path):
    """Media are checked per (url, key): a depth key reusing an RGB video gets the pixel-format check."""
    root = make_dataset(tmp_path / "ds", episodes=2, length=LENGTH, size=(32, 48), depth=True)
    edit_every_line(root, EP2, lambda r: r["depths_1"].update(url="cam_high/ep_000001.mp4"))
    rep = validate(root, progress=False)
    assert any("has pixel format yuv420p" in p.message for p in rep.problems), [str(p) for p in rep.problems]
