"""Where things live inside a Dexdata dataset, and the one check that keeps media urls inside it."""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

JSONL_DIR = "jsonl"
VIDEO_DIR = "video"
INDEX_CACHE = "index_cache.json"


def video_rel(camera: str, episode: str, depth: bool = False) -> str:
    """The url (relative to ``video/``) of one camera's video for one episode."""
    folder = f"{camera}_depth" if depth else camera
    return f"{folder}/{episode}.mp4"


def url_problem(root: Path, url: object) -> str | None:
    """Why ``url`` may not be used, or None when it is a safe path inside ``<root>/video``.

    Rejected: non-strings, empty strings, absolute paths, any ``..`` component, backslashes, and paths
    whose real location (after following symlinks) lies outside the dataset root.
    """
    if not isinstance(url, str) or not url:
        return f"url must be a non-empty string, got {url!r}"
    if "\\" in url or "\x00" in url:
        return f"url {url!r} holds a backslash or NUL"
    p = PurePosixPath(url)
    if p.is_absolute() or url.startswith("~"):
        return f"url {url!r} is absolute; urls are relative to video/"
    if ".." in p.parts:
        return f"url {url!r} climbs out with '..'"
    real_root = os.path.realpath(root)
    real = os.path.realpath(os.path.join(root, VIDEO_DIR, url))
    if os.path.commonpath([real_root, real]) != real_root:
        return f"url {url!r} resolves (through a symlink) to {real}, outside the dataset"
    return None
