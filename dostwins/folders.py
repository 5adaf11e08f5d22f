"""Output folders of a run: made when it starts, gone again if it fails before putting anything in them."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def output_folder(path: Path) -> Iterator[Path]:
    """Create ``path`` and its missing parents for the block; if the block raises, remove those of them that
    it created and that are still empty (deepest first), then re-raise. A folder that existed before, or that
    holds anything (a log, a partial result), is never removed."""
    path = Path(path)
    made = [p for p in (path, *path.parents) if not p.exists()]  # deepest first
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        for p in made:
            try:
                p.rmdir()  # only ever removes an empty folder
            except OSError:
                break  # not empty: nor are the folders above it
        raise
