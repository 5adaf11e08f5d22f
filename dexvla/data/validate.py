"""``dexvla data validate``: check every line and every referenced file of a dataset; change nothing.

Each problem is one ``path:line: message`` (line 0 = the file as a whole). Checked: meta.json;
episodes.jsonl (valid records, one per episode); the index cache (corrupt; stale is a warning); every jsonl line
(JSON syntax, required keys and types, finite numbers, dims and media keys consistent across the episode
and with meta.json, urls inside the dataset); every referenced video (exists, opens, decodes at the
highest referenced frame -- every frame with ``deep``, resolution and pixel format as meta.json says,
``frame_idx`` within the video's frame count) and image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import av
from tqdm import tqdm

from .episode import EpisodeTable, Problem, parse_episode
from .errors import DexdataError
from .fsio import leftovers
from .index import list_jsonl, read_cache
from .meta import EPISODES_FILE, META_FILE, DatasetMeta, duplicate_episode_records, read_meta
from .paths import INDEX_CACHE, JSONL_DIR, VIDEO_DIR
from .video import DEPTH_PIX_FMT, VideoDecoder, read_image


@dataclass
class Report:
    problems: list[Problem] = field(default_factory=list)
    warnings: list[Problem] = field(default_factory=list)
    episodes: int = 0
    frames: int = 0
    videos: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class _VideoUse:
    first: tuple[str, int]  # (jsonl path as reported, line) of the first reference
    key: str
    kind: str
    max_frame: tuple[int, str, int] = (-1, "", 0)  # (frame_idx, where, line)


def validate(root: str | Path, deep: bool = False, progress: bool = True) -> Report:
    root = Path(root)
    rep = Report()
    shown = str(root)

    def rel(*parts: str) -> str:
        return os.path.join(shown, *parts)

    if not root.is_dir():
        rep.problems.append(Problem(shown, 0, "no such dataset folder"))
        return rep
    meta: DatasetMeta | None = None
    try:
        meta = read_meta(root)
    except DexdataError as e:  # meta.json, or a record of episodes.jsonl
        rep.problems.append(Problem(e.where, e.line if e.line is not None else 1, e.message))
    try:
        for line, name, first in duplicate_episode_records(root):
            rep.problems.append(Problem(rel(EPISODES_FILE), line, f"duplicate record of episode {name!r} (first at "
                                                                  f"line {first}); readers use the last one, the "
                                                                  f"next writer drops the others"))
    except DexdataError as e:  # a bad line: reported above unless meta.json failed first
        bad = Problem(e.where, e.line if e.line is not None else 1, e.message)
        if bad not in rep.problems:
            rep.problems.append(bad)
    if meta is None and not (root / META_FILE).exists():
        rep.warnings.append(Problem(rel(META_FILE), 0, "missing: fps (30 assumed), names, non-delta dims and what the "
                                                       "actions are (absolute assumed) are unknown; `dexvla data "
                                                       "init` writes one"))
    try:
        files = list_jsonl(root)
    except DexdataError as e:
        rep.problems.append(Problem(shown, 0, e.message))
        return rep
    if not files:
        rep.problems.append(Problem(rel(JSONL_DIR), 0, "no episode files (*.jsonl)"))
    _check_cache(root, rel, rep)
    for path in leftovers(root):
        rep.warnings.append(Problem(os.path.join(shown, os.path.relpath(path, root)), 0,
                                    "temporary file of an interrupted write (the next writer removes it)"))

    cameras = {c.key: c for c in meta.cameras} if meta else {}
    depth_cams = {c.depth_key: c for c in meta.cameras if c.depth} if meta else {}
    videos: dict[tuple[str, str], _VideoUse] = {}  # by (url, key): a file used as two views is checked as each
    for f in tqdm(files, desc="episodes", unit="ep", disable=not progress, leave=False):
        where = rel(JSONL_DIR, f)
        parsed = parse_episode(root, root / JSONL_DIR / f, f[: -len(".jsonl")], collect=True, report_as=where)
        rep.problems.extend(parsed.problems)
        rep.episodes += 1
        t = parsed.table
        if t is not None:
            rep.frames += len(t)
            if meta is not None:
                _check_against_meta(t, meta, where, rep)
        for line, key, kind, url, fidx in parsed.refs:
            use = videos.get((url, key))
            if use is None:
                use = videos[(url, key)] = _VideoUse((where, line), key, kind)
            if fidx > use.max_frame[0]:
                use.max_frame = (fidx, where, line)

    for (url, _key), use in tqdm(videos.items(), desc="media", unit="file", disable=not progress, leave=False):
        _check_media(root, url, use, cameras, depth_cams, deep, rep)
        rep.videos += use.kind == "video"
    return rep


def _check_cache(root: Path, rel: Callable[..., str], rep: Report) -> None:
    path = rel(JSONL_DIR, INDEX_CACHE)
    _cache, problem = read_cache(root)
    if problem is None or problem == "missing":
        return
    if problem.startswith("stale"):  # a generated file behind the data: readers rebuild it, nothing is wrong
        rep.warnings.append(Problem(path, 0, f"index cache is {problem}; readers rebuild it"))
    else:
        rep.problems.append(Problem(path, 1, f"index cache is {problem}; readers rebuild it (or delete the file)"))


def _check_against_meta(t: EpisodeTable, meta: DatasetMeta, where: str, rep: Report) -> None:
    line = 1
    if meta.state_dim is not None and t.state.shape[1] not in (0, meta.state_dim):
        rep.problems.append(Problem(where, line, f"state has {t.state.shape[1]} values, meta.json says state_dim "
                                                 f"{meta.state_dim}"))
    if meta.action_dim is not None and t.action_stored and t.action.shape[1] != meta.action_dim:
        rep.problems.append(Problem(where, line, f"action has {t.action.shape[1]} values, meta.json says action_dim "
                                                 f"{meta.action_dim}"))
    want = {c.key for c in meta.cameras} | {c.depth_key for c in meta.cameras if c.depth}
    have = set(t.media)
    if want - have:
        rep.problems.append(Problem(where, line, f"lacks {sorted(want - have)}, which meta.json lists"))
    if have - want:
        rep.problems.append(Problem(where, line, f"has {sorted(have - want)}, which meta.json does not list"))


def _check_media(root: Path, url: str, use: _VideoUse, cameras: dict, depth_cams: dict, deep: bool,
                 rep: Report) -> None:
    where, line = use.first
    path = root / VIDEO_DIR / url
    try:
        exists = path.is_file()
    except OSError as e:  # e.g. a name too long for the file system
        rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url[:80]} cannot be opened: {e.strerror}"))
        return
    if not exists:
        rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} does not exist"))
        return
    if use.kind == "image":
        try:
            read_image(path)
        except (av.error.FFmpegError, OSError, ValueError) as e:
            rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} is not a readable image ({e})"))
        return
    try:
        dec = VideoDecoder(path)
    except (av.error.FFmpegError, OSError, ValueError) as e:
        rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} is not a readable video ({e})"))
        return
    try:
        n = len(dec)
        fidx, fwhere, fline = use.max_frame
        if fidx >= n:
            rep.problems.append(Problem(fwhere, fline, f"{use.key}.frame_idx {fidx} is out of range: "
                                                       f"{VIDEO_DIR}/{url} has {n} frames"))
        is_depth = use.key.startswith("depths_")
        if is_depth and dec.pix_fmt not in (DEPTH_PIX_FMT, "gray16be"):
            rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} has pixel format {dec.pix_fmt}; "
                                                     f"depth videos are {DEPTH_PIX_FMT}"))
        cam = (depth_cams if is_depth else cameras).get(use.key)
        if cam is not None and (dec.height, dec.width) != (cam.height, cam.width):
            rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} is {dec.width}x{dec.height}, "
                                                     f"meta.json says {cam.width}x{cam.height}"))
        try:
            for i in (range(n) if deep else [min(max(fidx, 0), n - 1)] if n else []):
                dec.get(i)
        except (av.error.FFmpegError, ValueError, IndexError) as e:
            rep.problems.append(Problem(where, line, f"{use.key}: {VIDEO_DIR}/{url} fails to decode: {e}"))
    finally:
        dec.close()
