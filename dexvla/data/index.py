"""``jsonl/index_cache.json``: the list of episodes and their frame counts, kept fresh by file stats.

Layout (Dexbotic-compatible at the top level)::

    {"meta_data": {"total_samples": N, "total_jsonl_files": E, <meta.json fields>,
                   "file_stats": {"<episode>.jsonl": [size, mtime_ns], ...}, "meta_stat": [size, mtime_ns]},
     "data": {"<episode>.jsonl": n_frames, ...}}

Paths are relative to ``jsonl/``. The cache is stale when the set of jsonl files or any file's size or
mtime differs from what it recorded, or meta.json's content does (a meta.json rewritten with the same content
leaves it fresh); a stale, corrupt or missing cache is
rebuilt by counting lines (no JSON parsing), and written back unless the caller asked not to write.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import DexdataError
from .fsio import write_json_atomic
from .meta import META_FILE, read_json
from .paths import INDEX_CACHE, JSONL_DIR


@dataclass(frozen=True)
class EpisodeRef:
    name: str  # jsonl path relative to jsonl/, without the .jsonl suffix
    jsonl: Path
    frames: int


def _stat(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def list_jsonl(root: Path) -> list[str]:
    """Episode files under ``jsonl/`` (recursively), relative, sorted; hidden files are skipped."""
    base = Path(root) / JSONL_DIR
    if not base.is_dir():
        raise DexdataError(root, f"not a Dexdata dataset: no {JSONL_DIR}/ folder")
    out = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        rel_dir = os.path.relpath(dirpath, base)
        for fn in filenames:
            if fn.endswith(".jsonl") and not fn.startswith("."):
                out.append(fn if rel_dir == "." else f"{rel_dir}/{fn}".replace(os.sep, "/"))
    return sorted(out)


def count_lines(path: Path) -> int:
    """Frames in an episode file: its non-blank lines."""
    n = 0
    with open(path, "rb") as f:
        for line in f:
            if line.strip():
                n += 1
    return n


def fresh_stats(root: Path, files: list[str]) -> dict[str, list[int] | None]:
    base = Path(root) / JSONL_DIR
    return {rel: _stat(base / rel) for rel in files}


def cache_problem(root: Path, cache: Any) -> str | None:
    """Why a loaded cache cannot be trusted (or None when it matches the files on disk)."""
    if not isinstance(cache, dict) or not isinstance(cache.get("data"), dict) or not isinstance(
            cache.get("meta_data"), dict):
        return "corrupt: expected {'meta_data': {...}, 'data': {...}}"
    md = cache["meta_data"]
    stats = md.get("file_stats")
    if not isinstance(stats, dict):
        return "stale: written by a tool that records no file stats"
    files = list_jsonl(root)
    if sorted(cache["data"]) != files:
        return f"stale: lists {len(cache['data'])} episode files, jsonl/ holds {len(files)}"
    now = fresh_stats(root, files)
    for rel in files:
        if stats.get(rel) != now[rel]:
            return f"stale: {rel} changed since the cache was written"
        if not isinstance(cache["data"][rel], int) or cache["data"][rel] < 0:
            return f"corrupt: bad frame count for {rel}"
    if md.get("meta_stat") != _stat(Path(root) / META_FILE) and not _same_meta(root, md):
        return f"stale: {META_FILE} changed since the cache was written"
    if md.get("total_samples") != sum(cache["data"].values()):
        return "corrupt: total_samples does not match the per-file counts"
    return None


_CACHE_KEYS = ("total_samples", "total_jsonl_files", "file_stats", "meta_stat")


def _same_meta(root: Path, md: dict[str, Any]) -> bool:
    """Whether the cache's copy of meta.json holds what meta.json holds now (its stats differ: rewritten)."""
    path = Path(root) / META_FILE
    if not path.exists():
        return False
    try:
        now = read_json(path, "metadata")
    except DexdataError:
        return False
    if not isinstance(now, dict):
        return False
    return {k: v for k, v in md.items() if k not in _CACHE_KEYS} == {k: v for k, v in now.items() if k != "episodes"}


def build_cache(root: Path, meta_json: dict[str, Any] | None) -> dict[str, Any]:
    files = list_jsonl(root)
    stats = fresh_stats(root, files)
    base = Path(root) / JSONL_DIR
    data = {rel: count_lines(base / rel) for rel in files}
    md: dict[str, Any] = {"total_samples": sum(data.values()), "total_jsonl_files": len(files)}
    if meta_json:
        md.update({k: v for k, v in meta_json.items() if k != "episodes"})
    md["file_stats"] = stats
    md["meta_stat"] = _stat(Path(root) / META_FILE)
    return {"meta_data": md, "data": data}


def read_cache(root: Path) -> tuple[dict | None, str | None]:
    """The cache as stored and why it cannot be used: (cache, None) when fresh, (None|cache, reason)."""
    path = Path(root) / JSONL_DIR / INDEX_CACHE
    if not path.exists():
        return None, "missing"
    try:
        cache = read_json(path, "cache")
    except DexdataError as e:
        return None, f"corrupt: {e.message}"
    problem = cache_problem(root, cache)
    return (cache, problem)


def load_index(root: Path, meta_json: dict[str, Any] | None, write: bool = True) -> list[EpisodeRef]:
    """The dataset's episodes, from a fresh cache, or rebuilt (and written back when ``write``)."""
    cache, problem = read_cache(root)
    if problem is not None:
        cache = build_cache(root, meta_json)
        if write:
            try:
                write_json_atomic(Path(root) / JSONL_DIR / INDEX_CACHE, cache)
            except OSError:
                pass  # a read-only dataset is fine: the index lives in memory
    base = Path(root) / JSONL_DIR
    return [EpisodeRef(rel[: -len(".jsonl")], base / rel, n) for rel, n in sorted(cache["data"].items())]
