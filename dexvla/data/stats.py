"""Normalization statistics: streaming computation over a dataset, and ``norm_stats.json``.

``norm_stats.json``::

    {"norm_stats": {"state": {"min", "max", "mean", "std", "q01", "q99"}, "action": {...}, "stored_action": {...}},
     "method": "quantile", "action_mode": "delta", "horizon": 16, "non_delta_dims": [6],
     "periodic_dims": [], "source": {"dataset": ..., "frames": N, "episodes": E, "sampled": false}}

Action statistics describe actions as the model sees them: after chunking to ``horizon`` steps and
the delta/relative transform, over every non-padded chunk position; ``stored_action`` describes the actions as
the dataset stores them, one per frame (the mean-action baseline answers its mean). Means and stds are exact in
float64 (per-batch moments merged with Chan et al.'s formula). Quantiles are exact (``np.quantile``)
while the values seen fit a buffer of ``exact_limit`` rows; past it they come from a per-dim histogram
of 4096 bins, seeded with the buffer's range and doubled as new data arrives (bins merge pairwise, so no
count is ever re-guessed), interpolated within a bin: the error is below one bin width.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
from tqdm import tqdm

from .errors import DexdataError
from .fsio import write_json_atomic
from .meaning import check_action_mode, resolve_action_mode
from .meta import META_FILE, read_json
from .transforms import ACTION_MODES, NORM_METHODS, KeyStats, chunk_episode, to_delta

if TYPE_CHECKING:
    from .reader import DexdataReader

NORM_STATS_FILE = "norm_stats.json"
DATASET_STATS_GLOB = "norm_stats.*.json"  # the stats of a run's further datasets (stats_file)


def stats_file(index: int, name: str) -> str:
    """The stats file of dataset ``index`` of a run (in its output folder and its checkpoints): the first one's is
    ``norm_stats.json`` (what a reader of one dataset loads), the others' ``norm_stats.<name>.json``."""
    return NORM_STATS_FILE if index == 0 else f"norm_stats.{name}.json"


class RunningStats:
    """Streaming per-dim min, max, mean, std and quantiles of vectors."""

    def __init__(self, bins: int = 4096, exact_limit: int = 200_000):
        if bins < 2 or bins % 2:
            raise ValueError("bins must be an even number >= 2")
        self.bins = bins
        self.exact_limit = exact_limit
        self.count = 0
        self._mean = self._m2 = self._min = self._max = None
        self._buffer: list[np.ndarray] | None = []  # raw rows until exact_limit, then None
        self._lo = self._width = self._hist = None

    def update(self, x: np.ndarray) -> None:
        """Add a batch ``x[N, D]``."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2:
            raise ValueError(f"expected [N, D], got shape {x.shape}")
        if len(x) == 0:
            return
        if self._mean is None:
            d = x.shape[1]
            self._mean, self._m2 = np.zeros(d), np.zeros(d)
            self._min, self._max = np.full(d, np.inf), np.full(d, -np.inf)
        elif x.shape[1] != len(self._mean):
            raise ValueError(f"expected {len(self._mean)} dims, got {x.shape[1]}")
        # Chan et al.'s merge of (count, mean, M2): exact in float64 even when |mean| >> std
        n_b = len(x)
        mean_b = x.mean(0)
        m2_b = np.square(x - mean_b).sum(0)
        n = self.count + n_b
        delta = mean_b - self._mean
        self._mean = self._mean + delta * (n_b / n)
        self._m2 = self._m2 + m2_b + np.square(delta) * (self.count * n_b / n)
        self._min = np.minimum(self._min, x.min(0))
        self._max = np.maximum(self._max, x.max(0))
        self.count = n
        if self._buffer is not None:
            self._buffer.append(x)
            if self.count <= self.exact_limit:
                return
            x = np.concatenate(self._buffer)  # too many to keep: switch to the histogram
            self._buffer = None
            lo, hi = x.min(0), x.max(0)
            span = np.maximum(hi - lo, np.maximum(np.abs(lo), 1.0) * 1e-6)
            self._lo, self._width = lo, span * (1 + 1e-9) / self.bins
            self._hist = np.zeros((x.shape[1], self.bins), dtype=np.int64)
        self._grow(x.min(0), x.max(0))
        idx = np.floor((x - self._lo) / self._width).astype(np.int64)
        np.clip(idx, 0, self.bins - 1, out=idx)
        for d in range(x.shape[1]):
            self._hist[d] += np.bincount(idx[:, d], minlength=self.bins)

    @property
    def exact(self) -> bool:
        """True while quantiles are computed from every value seen."""
        return self._buffer is not None

    @property
    def bin_width(self) -> np.ndarray | None:
        """Per-dim histogram bin width (the bound on quantile error), None while exact."""
        return None if self._width is None else self._width.copy()

    def _grow(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Double the range of dims whose histogram does not cover [lo, hi], merging bin pairs."""
        half = self.bins // 2
        for d in range(len(lo)):
            while lo[d] < self._lo[d] or hi[d] >= self._lo[d] + self._width[d] * self.bins:
                merged = self._hist[d].reshape(half, 2).sum(1)
                self._hist[d] = 0
                if lo[d] < self._lo[d]:  # extend leftwards: old range becomes the right half
                    self._hist[d, half:] = merged
                    self._lo[d] -= self._width[d] * self.bins
                else:
                    self._hist[d, :half] = merged
                self._width[d] *= 2

    def quantile(self, q: float) -> np.ndarray:
        if self.count == 0:
            raise ValueError("no data")
        if self._buffer is not None:
            return np.quantile(np.concatenate(self._buffer), q, axis=0)
        cdf = np.cumsum(self._hist, axis=1)
        target = q * self.count
        out = np.empty(len(cdf))
        for d in range(len(cdf)):
            b = int(np.searchsorted(cdf[d], target, side="left"))
            b = min(b, self.bins - 1)
            before = cdf[d, b - 1] if b else 0
            inside = self._hist[d, b]
            frac = (target - before) / inside if inside else 0.5
            out[d] = self._lo[d] + (b + frac) * self._width[d]
        return np.clip(out, self._min, self._max)

    def result(self) -> KeyStats:
        if self.count == 0:
            raise ValueError("no data")
        return KeyStats(min=self._min, max=self._max, mean=self._mean, std=np.sqrt(self._m2 / self.count),
                        q01=self.quantile(0.01), q99=self.quantile(0.99))


@dataclass
class NormStats:
    stats: dict[str, KeyStats]
    method: str = "quantile"
    action_mode: str = "absolute"
    horizon: int = 1
    non_delta_dims: Sequence[int] = ()
    periodic_dims: Sequence[int] = ()
    source: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"norm_stats": {k: v.to_json() for k, v in self.stats.items()}, "method": self.method,
                "action_mode": self.action_mode, "horizon": self.horizon,
                "non_delta_dims": list(self.non_delta_dims), "periodic_dims": list(self.periodic_dims),
                "source": self.source or {}}

    def save(self, path: str | Path) -> None:
        write_json_atomic(Path(path), self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        """A ``norm_stats.json`` (or the one in a folder). One in a dataset's folder that differences actions the
        dataset's ``meta.json`` says are already deltas (a file from before that was refused) is refused."""
        path = Path(path)
        if path.is_dir():
            path = path / NORM_STATS_FILE
        if not path.exists():
            raise DexdataError(path, "missing: run `dexvla data stats DATASET`")
        data = read_json(path, "norm stats")
        if not isinstance(data, dict) or not isinstance(data.get("norm_stats"), dict):
            raise DexdataError(path, "expected an object with a 'norm_stats' object")
        stats = {}
        for key, val in data["norm_stats"].items():
            if not isinstance(val, dict):
                raise DexdataError(path, f"norm_stats.{key} must be an object")
            missing = [f for f in KeyStats.FIELDS if f not in val]
            if missing:
                raise DexdataError(path, f"norm_stats.{key} lacks {', '.join(missing)}")
            try:
                stats[key] = KeyStats(**{f: val[f] for f in KeyStats.FIELDS})
            except (TypeError, ValueError) as e:
                raise DexdataError(path, f"norm_stats.{key}: {e}") from None
        # what the action statistics describe: guessing it would normalize deltas with absolute stats
        missing = [k for k in ("method", "action_mode", "horizon") if k not in data]
        if missing:
            raise DexdataError(path, f"lacks {', '.join(missing)} (say what the statistics describe, as "
                                     f"`dexvla data stats` writes them)")
        method, mode, horizon = data["method"], data["action_mode"], data["horizon"]
        if method not in NORM_METHODS:
            raise DexdataError(path, f"method {method!r} is not one of {NORM_METHODS}")
        if mode not in ACTION_MODES:
            raise DexdataError(path, f"action_mode {mode!r} is not one of {ACTION_MODES}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise DexdataError(path, f"horizon must be a positive integer, got {horizon!r}")
        dims = {}
        for key in ("non_delta_dims", "periodic_dims"):
            val = data.get(key, [])
            if not isinstance(val, list) or not all(isinstance(d, int) and not isinstance(d, bool) for d in val):
                raise DexdataError(path, f"{key} must be a list of integers")
            dims[key] = val
        beside = path.parent / META_FILE  # statistics kept in a dataset's folder describe that dataset
        if mode != "absolute" and beside.exists():
            dataset = read_json(beside, "metadata")
            if isinstance(dataset, dict):  # (a bad meta.json is the reader's to report)
                check_action_mode(str(dataset.get("action_meaning", "absolute")), mode, path)
        return cls(stats=stats, method=method, action_mode=mode, horizon=horizon, source=data.get("source"), **dims)


def compute_norm_stats(reader: DexdataReader, action_mode: str = "absolute", horizon: int = 1, method: str = "quantile",
                       max_frames: int | None = 5_000_000, seed: int = 0, progress: bool = True) -> NormStats:
    """Statistics of ``state``, of actions as the model sees them and of the stored actions, over the whole
    dataset or, when it holds more than ``max_frames`` frames, over whole episodes drawn at random with ``seed``.
    ``action_mode`` ``auto`` takes the mode the dataset's ``action_meaning`` calls for; one that contradicts it
    is refused (:func:`~dexvla.data.meaning.resolve_action_mode`)."""
    if max_frames is not None and max_frames < 1:
        raise DexdataError("max_frames", f"must be >= 1, got {max_frames}")
    meta = reader.meta
    action_mode = resolve_action_mode(action_mode, meta.action_meaning, Path(reader.root) / META_FILE)
    order = list(range(reader.num_episodes))
    sampled = max_frames is not None and len(reader) > max_frames
    if sampled:
        rng = np.random.default_rng(seed)
        rng.shuffle(order)
        chosen, total = [], 0
        for ep in order:
            if total >= max_frames:
                break
            chosen.append(ep)
            total += reader.episodes[ep].frames
        order = sorted(chosen)
    state_rs, action_rs, stored_rs = RunningStats(), RunningStats(), RunningStats()
    frames = 0
    for ep in tqdm(order, desc="norm stats", unit="ep", disable=not progress, leave=False):
        table = reader.table(ep)
        chunks, is_pad = chunk_episode(table.action, horizon)
        rel = to_delta(chunks, table.state, action_mode, meta.non_delta_dims, meta.periodic_dims,
                       meta.periodic_range)
        action_rs.update(rel[~is_pad])
        stored_rs.update(table.action)
        if table.state.shape[1]:
            state_rs.update(table.state)
        frames += len(table)
    if action_rs.count == 0:
        raise DexdataError(reader.root, "no frames to compute statistics from")
    stats = {"action": action_rs.result(), "stored_action": stored_rs.result()}
    if state_rs.count:
        stats["state"] = state_rs.result()
    return NormStats(
        stats=stats, method=method, action_mode=action_mode, horizon=horizon,
        non_delta_dims=list(meta.non_delta_dims), periodic_dims=list(meta.periodic_dims),
        source={"dataset": str(reader.root), "episodes": len(order), "frames": frames, "sampled": sampled,
                **({"seed": seed, "max_frames": max_frames, "total_frames": len(reader)} if sampled else {})})
