"""Composable sample transforms, shared by training and inference, each with its inverse.

A sample is a dict. The stages read and write these keys:

- ``state``: float32[D] the current state; ``actions``: float32[T, D] an action chunk;
- ``action_is_pad``: bool[T] (True where the chunk ran past the episode's end);
- ``state_dim_mask`` / ``action_dim_mask``: bool[D'] (True on real dims after :class:`PadDims`).

Training runs ``pipeline(sample)`` on what the reader returns. An observation at inference (no
``actions``) goes through the same stages, which then transform the state alone. The model's output chunk
goes back through ``pipeline.inverse({"actions": chunk, "state": raw_state})``: each stage's inverse
runs in reverse order and maps ``actions`` back towards raw robot actions, using the raw observation
``state`` where a stage needs it (delta / relative actions). The usual order is

    Chunk(T) -> DeltaActions(mode) -> Normalize(stats) -> PadDims(16)

Math lives in plain functions over arrays with leading batch dims (``to_delta``, ``from_delta``,
``chunk_episode``), so norm statistics computed over whole episodes use the same definitions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
from dexvla_client import actions as _actions
from dexvla_client.actions import DEFAULT_PERIOD

from ..config import ACTION_MODES, NORM_METHODS, PAD_MODES  # what the action section allows; data.stats reads them here
from .errors import DexdataError

Sample = dict[str, Any]
TENSOR_KEYS = ("state", "actions", "action_is_pad", "state_dim_mask", "action_dim_mask")  # array-valued keys


class Transform(Protocol):
    def __call__(self, sample: Sample) -> Sample: ...

    def inverse(self, sample: Sample) -> Sample: ...


# ---------------------------------------------------------------- chunking
def _gather_chunks(actions: np.ndarray, starts: np.ndarray, horizon: int, pad: str) -> tuple[np.ndarray, np.ndarray]:
    """Chunks ``actions[t : t + horizon]`` for each start t, the tail padded (the one padding rule)."""
    if pad not in PAD_MODES:
        raise ValueError(f"pad must be one of {PAD_MODES}, got {pad!r}")
    n = len(actions)
    if n == 0:
        raise ValueError("no actions to chunk")
    idx = starts[:, None] + np.arange(horizon)[None, :]
    is_pad = idx >= n
    chunks = actions[np.minimum(idx, n - 1)]  # "last": repeat the final action (the robot holds still)
    if pad == "zero":
        chunks = np.where(is_pad[..., None], 0.0, chunks)
    return chunks.astype(np.float32, copy=False), is_pad


def chunk_episode(actions: np.ndarray, horizon: int, pad: str = "last") -> tuple[np.ndarray, np.ndarray]:
    """All chunks of an episode: ``chunks[t, k] = actions[t + k]``, with the tail padded.

    Returns (float32[N, T, D], is_pad bool[N, T]). ``pad="last"`` repeats the final action (the robot
    holds still), ``"zero"`` fills zeros."""
    return _gather_chunks(np.asarray(actions), np.arange(len(actions)), horizon, pad)


def pad_window(window: np.ndarray, horizon: int, pad: str = "last") -> tuple[np.ndarray, np.ndarray]:
    """One chunk from the (possibly shorter) window of future actions that exist."""
    chunks, is_pad = _gather_chunks(np.asarray(window), np.zeros(1, dtype=np.int64), horizon, pad)
    return chunks[0], is_pad[0]


@dataclass
class Chunk:
    """Pad the reader's window of future actions to ``horizon`` steps and mark the padding."""

    horizon: int
    pad: str = "last"

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.pad not in PAD_MODES:
            raise ValueError(f"pad must be one of {PAD_MODES}, got {self.pad!r}")

    def __call__(self, sample: Sample) -> Sample:
        if "actions" not in sample:  # an observation at inference
            return sample
        out = dict(sample)
        out["actions"], out["action_is_pad"] = pad_window(np.asarray(sample["actions"]), self.horizon, self.pad)
        return out

    def inverse(self, sample: Sample) -> Sample:
        return sample


# ---------------------------------------------------------------- delta / relative actions
# The maths is the light client's (dexvla_client.actions: a client integrates served chunks with the same
# from_delta); here a chunk with more dims than its state is a DexdataError, the data layer's one error type.
def to_delta(actions: np.ndarray, state: np.ndarray, mode: str, non_delta: Sequence[int] = (),
             periodic: Sequence[int] = (), period: float = DEFAULT_PERIOD) -> np.ndarray:
    """:func:`dexvla_client.actions.to_delta`: absolute chunks ``actions[..., T, D]`` expressed against
    ``state[..., D]`` (``relative``: ``a[k] - s``; ``delta``: ``a[0] - s`` then ``a[k] - a[k-1]``; ``absolute``:
    unchanged), ``non_delta`` dims (grippers) absolute, ``periodic`` differences wrapped."""
    try:
        return _actions.to_delta(actions, state, mode, non_delta, periodic, period)
    except _actions.StateDimsError as e:
        raise DexdataError("actions", str(e)) from None


def from_delta(chunk: np.ndarray, state: np.ndarray, mode: str, non_delta: Sequence[int] = (),
               periodic: Sequence[int] = (), period: float = DEFAULT_PERIOD) -> np.ndarray:
    """:func:`dexvla_client.actions.from_delta`, the inverse of :func:`to_delta`; periodic dims come back wrapped
    into [-period/2, period/2)."""
    try:
        return _actions.from_delta(chunk, state, mode, non_delta, periodic, period)
    except _actions.StateDimsError as e:
        raise DexdataError("actions", str(e)) from None


@dataclass
class DeltaActions:
    """Absolute chunk -> delta or relative chunk (and back at inference)."""

    mode: str = "delta"
    non_delta_dims: Sequence[int] = ()
    periodic_dims: Sequence[int] = ()
    period: float = DEFAULT_PERIOD

    def __post_init__(self) -> None:
        if self.mode not in ACTION_MODES:
            raise ValueError(f"action mode must be one of {ACTION_MODES}, got {self.mode!r}")

    def _kw(self) -> dict[str, Any]:
        return {"non_delta": self.non_delta_dims, "periodic": self.periodic_dims, "period": self.period}

    def __call__(self, sample: Sample) -> Sample:
        if "actions" not in sample:
            return sample
        out = dict(sample)
        out["actions"] = to_delta(sample["actions"], sample["state"], self.mode, **self._kw())
        return out

    def inverse(self, sample: Sample) -> Sample:
        out = dict(sample)
        out["actions"] = from_delta(sample["actions"], sample["state"], self.mode, **self._kw())
        return out


# ---------------------------------------------------------------- normalization
@dataclass
class KeyStats:
    """Per-dim statistics of one key (``state`` or ``action``)."""

    min: np.ndarray
    max: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    FIELDS = ("min", "max", "mean", "std", "q01", "q99")

    def __post_init__(self) -> None:
        for f in self.FIELDS:
            setattr(self, f, np.asarray(getattr(self, f), dtype=np.float64).reshape(-1))
        dims = {len(getattr(self, f)) for f in self.FIELDS}
        if len(dims) != 1:
            raise ValueError(f"statistics disagree on the number of dims: {sorted(dims)}")

    @property
    def dim(self) -> int:
        return len(self.min)

    def to_json(self) -> dict[str, list[float]]:
        return {f: getattr(self, f).tolist() for f in self.FIELDS}


_EPS = 1e-8


def _scale(stats: KeyStats, method: str) -> tuple[np.ndarray, np.ndarray]:
    """(center, half-width) so that normalized = (x - center) / half; constant dims map to 0."""
    if method == "quantile":
        lo, hi = stats.q01, stats.q99
        center, half = (hi + lo) / 2, (hi - lo) / 2
    elif method == "minmax":
        lo, hi = stats.min, stats.max
        center, half = (hi + lo) / 2, (hi - lo) / 2
    elif method == "zscore":
        center, half = stats.mean, stats.std
    else:
        raise ValueError(f"normalization method must be one of {NORM_METHODS}, got {method!r}")
    return center, np.where(half < _EPS, 1.0, half)


@dataclass
class Normalize:
    """Map ``state`` and ``actions`` to about [-1, 1] (quantile q01/q99, min/max) or z-scores.

    ``stats`` maps ``"state"`` and ``"action"`` to :class:`KeyStats`; a key the stage normalizes
    but the stats lack is an error. ``clip`` bounds normalized values to [-clip, clip] (None: no bound)."""

    stats: dict[str, KeyStats]
    method: str = "quantile"
    keys: Sequence[str] = ("state", "actions")
    clip: float | None = None
    _params: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, init=False, repr=False)

    STAT_KEY = {"state": "state", "actions": "action"}

    def __post_init__(self) -> None:
        if self.method not in NORM_METHODS:
            raise ValueError(f"normalization method must be one of {NORM_METHODS}, got {self.method!r}")
        for key in self.keys:
            skey = self.STAT_KEY.get(key, key)
            if skey not in self.stats:
                raise DexdataError("norm_stats.json", f"no statistics for {skey!r} (has {sorted(self.stats)})")
            c, h = _scale(self.stats[skey], self.method)
            self._params[key] = (c.astype(np.float32), h.astype(np.float32))

    def _check(self, key: str, x: np.ndarray) -> None:
        want = len(self._params[key][0])
        if x.shape[-1] != want:
            raise DexdataError("norm_stats.json", f"{self.STAT_KEY.get(key, key)} statistics have {want} dims, "
                                                  f"the sample's {key} has {x.shape[-1]}")

    def __call__(self, sample: Sample) -> Sample:
        out = dict(sample)
        for key in self.keys:
            if key == "actions" and key not in sample:
                continue
            x = np.asarray(sample[key], dtype=np.float32)
            self._check(key, x)
            c, h = self._params[key]
            y = (x - c) / h
            out[key] = np.clip(y, -self.clip, self.clip) if self.clip is not None else y
        return out

    def inverse(self, sample: Sample) -> Sample:
        out = dict(sample)
        if "actions" in self.keys:
            x = np.asarray(sample["actions"], dtype=np.float32)
            self._check("actions", x)
            c, h = self._params["actions"]
            out["actions"] = x * h + c
        return out


# ---------------------------------------------------------------- padding dims
@dataclass
class PadDims:
    """Zero-pad ``state`` and ``actions`` to ``dim`` dims and record which dims are real.

    ``index`` places source dim i at target dim ``index[i]`` (default: the first dims), e.g. a
    7-dim single arm into slots 0-6 and a 14-dim dual arm into 0-6 and 8-14 of a 16-dim layout
    (:mod:`dexvla.data.layout` reads a dataset's from its meta.json); ``state_index`` does the same for the state
    (default: ``index``). Losses weight dims by ``action_dim_mask``; the inverse gathers the source dims back."""

    dim: int = 16
    index: Sequence[int] | None = None
    state_index: Sequence[int] | None = None

    def _index(self, d: int, state: bool = False) -> np.ndarray:
        """Where a ``d``-dim action (``state``: state) vector's dims go."""
        what = "state_index" if state and self.state_index is not None else "index"
        index = getattr(self, what)
        idx = np.arange(d) if index is None else np.asarray(index, dtype=np.int64)
        if len(idx) != d:
            raise DexdataError("PadDims", f"{what} places {len(idx)} dims, the data has {d}")
        if d > self.dim or (len(idx) and (idx.max() >= self.dim or idx.min() < 0)) or len(set(idx.tolist())) != d:
            raise DexdataError("PadDims", f"cannot place {d} dims at {idx.tolist()} in {self.dim}")
        return idx

    def _pad(self, x: np.ndarray, state: bool = False) -> tuple[np.ndarray, np.ndarray]:
        idx = self._index(x.shape[-1], state)
        out = np.zeros(x.shape[:-1] + (self.dim,), dtype=np.float32)
        out[..., idx] = x
        mask = np.zeros(self.dim, dtype=bool)
        mask[idx] = True
        return out, mask

    def mask(self, d: int) -> np.ndarray:
        """The dim mask of a ``d``-dim source vector: True where its dims land."""
        mask = np.zeros(self.dim, dtype=bool)
        mask[self._index(d)] = True
        return mask

    def __call__(self, sample: Sample) -> Sample:
        out = dict(sample)
        out["state"], out["state_dim_mask"] = self._pad(np.asarray(sample["state"], dtype=np.float32), state=True)
        if "actions" in sample:
            out["actions"], out["action_dim_mask"] = self._pad(np.asarray(sample["actions"], dtype=np.float32))
        return out

    def inverse(self, sample: Sample, source_dim: int | None = None) -> Sample:
        """Gather the source dims back from ``actions[..., dim]``: by ``index`` when given, else by the
        sample's ``action_dim_mask`` (1-D, or batched with equal rows) or ``source_dim``."""
        out = dict(sample)
        x = np.asarray(sample["actions"], dtype=np.float32)
        if self.index is not None:
            idx = self._index(len(self.index))
        elif "action_dim_mask" in sample:
            mask = np.asarray(sample["action_dim_mask"], dtype=bool).reshape(-1, self.dim)
            if not (mask == mask[0]).all():
                raise DexdataError("PadDims", "the batch mixes dim layouts; invert each sample on its own")
            idx = np.flatnonzero(mask[0])
        elif source_dim is not None:
            idx = self._index(source_dim)
        else:
            raise DexdataError("PadDims", "inverse needs action_dim_mask or the source dim")
        out["actions"] = x[..., idx]
        return out


# ---------------------------------------------------------------- composition
@dataclass
class Pipeline:
    """Stages applied in order; ``inverse`` runs their inverses in reverse order."""

    stages: list[Any]

    def __call__(self, sample: Sample) -> Sample:
        for stage in self.stages:
            sample = stage(sample)
        return sample

    def inverse(self, sample: Sample) -> Sample:
        for stage in reversed(self.stages):
            sample = stage.inverse(sample)
        return sample

    @property
    def horizon(self) -> int:
        """How many future actions the reader must supply (the Chunk stage's horizon, else 1)."""
        return max((s.horizon for s in self.stages if isinstance(s, Chunk)), default=1)
