"""What ``dostwins view TARGET`` was given: a scene (name or file), an episode ``.jsonl``, a Dexdata dataset
folder, an evaluation folder (``dostwins eval --out``) or a replay folder (``dostwins replay --out``, one
episode or a dataset's). :func:`detect` tells which, or raises a one-line ``ValueError`` /
``FileNotFoundError`` saying what a target may be."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dexvla.data.paths import JSONL_DIR

KINDS = ("scene", "episode", "dataset", "eval", "replay")
WHAT = ("a scene name or .toml file, an episode .jsonl, a Dexdata dataset folder, an evaluation folder or a "
        "replay folder")


@dataclass(frozen=True)
class Target:
    kind: str  # one of KINDS
    path: Path  # the scene file, episode file or folder

    def __str__(self) -> str:
        return f"{self.kind} {self.path}"


def detect(target: str | Path) -> Target:
    """The kind of ``target`` (see the module's docstring)."""
    from ..replay.episode import locate
    from ..replay.setup import scene_path

    p = Path(target)
    if p.is_dir():
        if (p / "report.json").is_file() or (p / "summary.json").is_file():
            return Target("replay", p)
        if (p / "eval.json").is_file() or (p / "results.json").is_file():
            return Target("eval", p)
        if (p / "meta.json").is_file() or (p / JSONL_DIR).is_dir():
            return Target("dataset", p)
        raise ValueError(f"{p}: a folder without meta.json or {JSONL_DIR}/ (dataset), eval.json (evaluation) or "
                         f"report.json / summary.json (replay); view takes {WHAT}")
    if p.suffix == ".jsonl":
        locate(p)  # a one-line error when it is not <dataset>/jsonl/<episode>.jsonl
        return Target("episode", p)
    if p.suffix == ".toml" and p.is_file():
        return Target("scene", p.absolute())
    if p.exists():
        raise ValueError(f"{p}: not something to view; view takes {WHAT}")
    try:
        return Target("scene", scene_path(str(target)))
    except FileNotFoundError:
        raise FileNotFoundError(f"{target}: no such file, folder or scene; view takes {WHAT}") from None
