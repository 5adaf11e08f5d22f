"""Crash-safe file writes: temporary names, fsync, atomic rename, and finding what a crash left behind."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator

TMP_MARK = ".tmp-"


def tmp_name(path: Path) -> Path:
    """A hidden sibling of ``path``, unique to this process and call, marked as temporary."""
    path = Path(path)
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def is_leftover(name: str) -> bool:
    return name.startswith(".") and TMP_MARK in name


def leftovers(root: Path) -> Iterator[Path]:
    """Temporary files under ``root`` (of writes that never finished, or of ones in progress)."""
    for dirpath, _dirs, files in os.walk(root):
        for fn in files:
            if is_leftover(fn):
                yield Path(dirpath) / fn


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: Path, text: str) -> None:
    """Write ``text`` and fsync it (no rename: for files that are renamed into place later)."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: readers see old or new, never half."""
    path = Path(path)
    tmp = tmp_name(path)
    try:
        write_synced(tmp, text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def link_or_copy(src: Path, dst: Path) -> None:
    """Put a copy of ``src`` at ``dst`` (a hard link where the file system allows), fsynced."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
        fsync_file(dst)


def write_json_atomic(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=1) + "\n")


class BadLine(ValueError):
    """A line of a JSON-lines file that is not valid JSON (and not a torn last line)."""

    def __init__(self, path: Path, line: int) -> None:
        self.path, self.line = Path(path), line
        super().__init__(f"{path}:{line}: not valid JSON")


def read_jsonl(path: Path) -> list[tuple[int, Any]]:
    """The values of a JSON-lines file written with :func:`append_line`, as (1-based line number, value);
    blank lines are skipped. A last line without its newline that is not valid JSON (a crash while
    appending) is skipped too; an invalid line anywhere else raises :class:`BadLine`. OSError propagates."""
    path = Path(path)
    lines = path.read_bytes().split(b"\n")
    out = []
    for i, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            out.append((i, json.loads(raw)))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            if i == len(lines):  # no newline after it: the append was cut short
                continue
            raise BadLine(path, i) from None
    return out


def append_line(path: Path, line: str) -> None:
    """Append one line and fsync it. A torn last line (a crash while appending) is cut off first, so
    it never ends up in the middle of the file; readers skip a torn last line."""
    path = Path(path)
    with open(path, "a+b") as f:
        size = f.seek(0, os.SEEK_END)
        if size:
            f.seek(max(0, size - 1))
            if f.read(1) != b"\n":  # find the last complete line and drop what follows it
                f.seek(0)
                data = f.read()
                f.truncate(data.rfind(b"\n") + 1)
        f.seek(0, os.SEEK_END)
        f.write(line.encode("utf-8") + b"\n")
        f.flush()
        os.fsync(f.fileno())
