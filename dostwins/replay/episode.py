"""A recorded episode as replay reads it: found from its jsonl path, with its dataset's metadata, its record in
``episodes.jsonl``, its lines (``state``, ``action``, the twin's ``sim`` key when present) and its frames.

A Dexdata episode lives at ``<dataset>/jsonl/<episode>.jsonl``; the dataset root (``meta.json``, ``video/``) is
the folder above ``jsonl/``. Lines are read through :mod:`dexvla.data` (the one parser of jsonl lines): states
and actions as float32 arrays, exactly as recorded, and the ``sim`` key of each line (a twin recording) from the
line itself. Frames are decoded in order, a chunk at a time, so a long episode never sits in memory whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dexvla.data.errors import DexdataError
from dexvla.data.meta import DatasetMeta
from dexvla.data.paths import JSONL_DIR
from dexvla.data.reader import DexdataReader

FRAME_CHUNK = 16  # frames decoded per request (one pass over a group of pictures)


def locate(jsonl: Path) -> tuple[Path, str]:
    """(dataset root, episode name) of an episode file: the root holds the ``jsonl/`` folder the file is in
    (episodes may sit in subfolders of it: their name is the path below ``jsonl/``, without ``.jsonl``)."""
    jsonl = Path(jsonl)
    if jsonl.suffix != ".jsonl":
        raise ValueError(f"{jsonl}: not an episode file (an episode is <dataset>/{JSONL_DIR}/<episode>.jsonl)")
    if not jsonl.is_file():
        raise FileNotFoundError(f"{jsonl}: no such episode file")
    full = jsonl.absolute()
    for parent in full.parents:
        if parent.name == JSONL_DIR:
            return parent.parent, full.relative_to(parent).with_suffix("").as_posix()
    raise ValueError(f"{jsonl}: not inside a dataset's {JSONL_DIR}/ folder (an episode is "
                     f"<dataset>/{JSONL_DIR}/<episode>.jsonl)")


@dataclass
class RecordedEpisode:
    """One recorded episode: ``state`` float32[N, Ds], ``action`` float32[N, Da] (as stored: the values a
    recorder passed, bit for bit), ``sim`` (the twin's per-line state, or None per line when not recorded)."""

    reader: DexdataReader
    index: int  # in the reader's episode list
    name: str
    jsonl: Path
    state: np.ndarray
    action: np.ndarray
    action_stored: bool
    sim: list[dict[str, Any] | None]
    executed: np.ndarray  # float32[N, Da]: the actions the twin executed (``action``, or a line's ``sim.executed``)

    @property
    def root(self) -> Path:
        return self.reader.root

    @property
    def meta(self) -> DatasetMeta:
        return self.reader.meta

    @property
    def record(self) -> dict[str, Any]:
        """The episode's record in ``episodes.jsonl`` (seed, task, robot, controller, scene, ...; {} if none)."""
        return dict(self.meta.episodes.get(self.name, {}))

    @property
    def collect(self) -> dict[str, Any]:
        """``meta.json``'s ``collect`` section (a dataset written by ``dostwins collect``; {} otherwise)."""
        c = self.meta.extra.get("collect")
        return dict(c) if isinstance(c, dict) else {}

    @property
    def steps(self) -> int:
        return len(self.state)

    @property
    def has_sim(self) -> bool:
        return all(s is not None for s in self.sim)

    def frames(self, camera: str) -> Iterator[np.ndarray]:
        """The recorded frames of ``camera`` (a meta.json camera name), uint8 HxWx3, in order."""
        key = self.meta.camera(camera).key
        for start in range(0, self.steps, FRAME_CHUNK):
            yield from self.reader.frames(self.index, key, list(range(start, min(start + FRAME_CHUNK, self.steps))))


def load_episode(jsonl: str | Path, reader: DexdataReader | None = None) -> RecordedEpisode:
    """The episode at ``<dataset>/jsonl/<name>.jsonl`` (``reader``: the dataset's, when one is open)."""
    jsonl = Path(jsonl)
    root, name = locate(jsonl)
    reader = reader or DexdataReader(root, write_cache=False)
    index = reader.episode_index(name)
    table = reader.table(index)
    sims: list[dict[str, Any] | None] = []
    executed = np.array(table.action, dtype=np.float32, copy=True)
    for t in range(len(table)):
        sim = table.line(t).get("sim")
        if sim is not None and not isinstance(sim, dict):
            raise DexdataError(jsonl, f"sim must be an object, got {type(sim).__name__}", t + 1)
        if sim is not None and "executed" in sim:  # a noise-injected collection (dostwins collect --action-noise)
            executed[t] = _executed(jsonl, sim["executed"], executed.shape[1], t + 1)
        sims.append(sim)
    present = [s is not None for s in sims]
    if any(present) and not all(present):
        raise DexdataError(jsonl, "has a 'sim' key on some lines only: all lines of an episode must agree",
                           present.index(False) + 1)
    return RecordedEpisode(reader=reader, index=index, name=name, jsonl=jsonl, state=table.state,
                           action=table.action, action_stored=table.action_stored, sim=sims, executed=executed)


def _executed(jsonl: Path, value: Any, dim: int, line: int) -> np.ndarray:
    """A line's ``sim.executed``: ``dim`` numbers, as its action."""
    try:
        a = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (dim,):
        raise DexdataError(jsonl, f"sim.executed must be {dim} numbers like the line's action", line)
    return a


def episode_files(root: str | Path) -> list[Path]:
    """Every episode file of the dataset at ``root``, in the dataset's order."""
    reader = DexdataReader(Path(root), write_cache=False)
    try:
        return [Path(e.jsonl) for e in reader.episodes]
    finally:
        reader.close()
