"""Output paths checked before the work starts: a calibration, a replay or a board whose ``--out`` (or
``--report``, ``--rrd``, ``--record``) cannot be written is a one-line error at once, not an ``OSError`` after
minutes of fitting."""

from __future__ import annotations

from pathlib import Path


def check_output(path: str | Path, option: str, folder: bool = False) -> Path:
    """``path`` can be written: a file (``folder=False``) that is not a folder, or a folder that is not a file,
    with no file standing where one of its parent folders would be. Raises ValueError naming ``option``."""
    path = Path(path)
    if path.exists():
        if folder and not path.is_dir():
            raise ValueError(f"{option} {path}: a file is there; give a folder")
        if not folder and path.is_dir():
            raise ValueError(f"{option} {path}: a folder is there; give a file name")
    for p in path.parents:
        if p.exists():
            if not p.is_dir():
                raise ValueError(f"{option} {path}: {p} is a file, not a folder")
            break
    return path
