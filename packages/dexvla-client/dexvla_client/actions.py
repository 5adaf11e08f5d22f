"""Delta and relative action chunks, and their inverse: the one definition of the maths (dexvla's data transforms,
norm statistics and scripted policies use these functions; ``dexvla.data.transforms`` re-exports them).

Functions take arrays with leading batch dims: chunks ``[..., T, D]`` against states ``[..., D]``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .types import ActionChunk

ACTION_MODES = ("absolute", "delta", "relative")  # how absolute actions are expressed (to_delta / from_delta)
DEFAULT_PERIOD = 2 * math.pi  # the period of periodic (angle) dims


class StateDimsError(ValueError):
    """A delta or relative chunk with more dims than the state it is expressed against."""


def wrap(x: np.ndarray, period: float) -> np.ndarray:
    """``x`` wrapped into [-period/2, period/2)."""
    return (x + period / 2) % period - period / 2


def moving_dims(d: int, non_delta: Sequence[int]) -> np.ndarray:
    """bool[d]: True on the dims that are differenced (all but ``non_delta``, the grippers)."""
    mask = np.ones(d, dtype=bool)
    mask[list(non_delta)] = False
    return mask


def _chunk_and_state(chunk: np.ndarray, state: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray, int]:
    if mode not in ACTION_MODES:
        raise ValueError(f"action mode must be one of {ACTION_MODES}, got {mode!r}")
    chunk = np.asarray(chunk, dtype=np.float32)
    state = np.asarray(state, dtype=np.float32)
    d = chunk.shape[-1]
    if state.shape[-1] < d:
        raise StateDimsError(f"{mode} actions need a state with >= {d} dims, got {state.shape[-1]}")
    return chunk, state, d


def to_delta(actions: np.ndarray, state: np.ndarray, mode: str, non_delta: Sequence[int] = (),
             periodic: Sequence[int] = (), period: float = DEFAULT_PERIOD) -> np.ndarray:
    """Express absolute chunks ``actions[..., T, D]`` against ``state[..., D]``.

    - ``relative``: ``a[k] - s`` (every step against the current state);
    - ``delta``: ``a[0] - s`` then ``a[k] - a[k-1]`` (per-step increments; with derived actions
      ``a[t] = s[t+1]`` this is ``s[t+k+1] - s[t+k]``, the Dexbotic delta);
    - ``absolute``: unchanged.

    ``non_delta`` dims (grippers) stay absolute; differences on ``periodic`` dims wrap into
    [-period/2, period/2). Raises :class:`StateDimsError` when the state has fewer dims than the actions."""
    if mode == "absolute":
        return actions
    actions, state, d = _chunk_and_state(actions, state, mode)
    ref = np.broadcast_to(state[..., None, :d], actions.shape)
    if mode == "delta":
        ref = np.concatenate([ref[..., :1, :], actions[..., :-1, :]], axis=-2)
    out = actions - ref
    if len(periodic):
        p = list(periodic)
        out[..., p] = wrap(out[..., p], period)
    keep = ~moving_dims(d, non_delta)
    out[..., keep] = actions[..., keep]
    return out


def from_delta(chunk: np.ndarray, state: np.ndarray, mode: str, non_delta: Sequence[int] = (),
               periodic: Sequence[int] = (), period: float = DEFAULT_PERIOD) -> np.ndarray:
    """The inverse of :func:`to_delta`; periodic dims come back wrapped into [-period/2, period/2)."""
    if mode == "absolute":
        return chunk
    chunk, state, d = _chunk_and_state(chunk, state, mode)
    moving = moving_dims(d, non_delta)
    steps = np.where(moving, chunk, 0.0)
    if mode == "delta":
        steps = np.cumsum(steps, axis=-2, dtype=np.float64).astype(np.float32)
    out = np.where(moving, state[..., None, :d] + steps, chunk).astype(np.float32)
    if len(periodic):
        p = list(periodic)
        out[..., p] = wrap(out[..., p], period)
    return out


def absolute(chunk: ActionChunk, state: np.ndarray) -> np.ndarray:
    """A chunk in absolute terms, integrated with the meaning it came with (``relative``: plus the state at request
    time, ``delta``: plus its running sum; gripper dims as they are); ``command`` actions (a space of their own) are
    executed as they are, like absolute targets."""
    if chunk.meaning in ("absolute", "command"):
        return np.asarray(chunk.actions, dtype=np.float32)
    return np.asarray(from_delta(chunk.actions, np.asarray(state, np.float32).reshape(-1), chunk.meaning,
                                 chunk.gripper_dims), dtype=np.float32)
