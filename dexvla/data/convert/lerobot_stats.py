"""LeRobot's statistics (``meta/stats.json`` and the ``stats/<feature>/<stat>`` columns of meta/episodes), for
the exporter: per episode exact min, max, mean, std, count and the ``QUANTILES`` of every numeric feature (per
dim) and of every camera (per channel, in [0, 1], shaped (3, 1, 1), over a sample of its frames); the dataset's
from its episodes' (exact but for the quantiles, which are count-weighted means of the episodes', as LeRobot
aggregates them).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from .lerobot_layout import QUANTILES, quantile_name


def vector_stats(x: np.ndarray, is_int: bool) -> dict[str, np.ndarray]:
    """LeRobot's per-dim statistics of one episode's values (N x D)."""
    x = x.reshape(len(x), -1)
    xf = x.astype(np.float64)
    lo, hi = (x.min(0), x.max(0)) if is_int else (xf.min(0), xf.max(0))
    out = {"min": lo, "max": hi, "mean": xf.mean(0), "std": xf.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[quantile_name(q)] = np.quantile(xf, q, axis=0)
    return out


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics in [0, 1] of sampled frames (K x H x W x 3 uint8), each (3, 1, 1) as LeRobot has them."""
    px = frames.reshape(-1, frames.shape[-1]).astype(np.float64) / 255.0
    shape = lambda v: np.asarray(v).reshape(-1, 1, 1)  # noqa: E731
    out = {"min": shape(px.min(0)), "max": shape(px.max(0)), "mean": shape(px.mean(0)), "std": shape(px.std(0)),
           "count": np.array([len(frames)])}
    for q in QUANTILES:
        out[quantile_name(q)] = shape(np.quantile(px, q, axis=0))
    return out


def aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The dataset's statistics from its episodes': exact min, max, mean and std; quantiles weighted by count."""
    counts = np.array([float(s["count"][0]) for s in stats])
    total = counts.sum()
    w = counts.reshape(-1, *[1] * stats[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in stats])
    mean = (means * w).sum(0) / total
    var = ((np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2) * w).sum(0) / total
    out = {"min": np.min([s["min"] for s in stats], axis=0), "max": np.max([s["max"] for s in stats], axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)])}
    for q in QUANTILES:
        name = quantile_name(q)
        out[name] = (np.stack([s[name] for s in stats]) * w).sum(0) / total
    return out


def stats_type(feature: dict[str, Any], stat: str) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    if feature["dtype"] == "video":
        return pa.list_(pa.list_(pa.list_(pa.float64())))
    return pa.list_(pa.int64() if feature["dtype"] == "int64" and stat in ("min", "max") else pa.float64())


def sample_indices(n: int) -> np.ndarray:
    """The frames of an episode its image statistics are taken from (as many as LeRobot samples)."""
    count = n if n < 100 else max(100, min(int(n ** 0.75), 10_000))
    return np.unique(np.round(np.linspace(0, n - 1, count)).astype(int))


def shrink(img: np.ndarray) -> np.ndarray:
    """Large images are strided down to about 150 pixels for their statistics, as LeRobot does."""
    h, w = img.shape[:2]
    if max(h, w) < 300:
        return img
    f = int(max(h, w) / 150)
    return img[::f, ::f]
