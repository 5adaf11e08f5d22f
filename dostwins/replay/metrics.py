"""The numbers a replay reports: image similarity (PSNR, SSIM), pose errors, summaries over time, and the first
step where an error passes its threshold.

PSNR is over the RGB channels of uint8 frames (peak 255); identical frames have no finite PSNR and count as
:data:`PSNR_CAP` dB. SSIM is scikit-image's (Wang et al. 2004: 7x7 windows, per channel, averaged), 1 for
identical frames. Orientation errors are the angle of the rotation between two poses, computed as
``2 atan2(|v|, |w|)`` of the relative quaternion (exactly 0 for equal poses, accurate for small angles).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

PSNR_CAP = 100.0  # dB given to a pair of identical frames


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of two uint8 images of one size."""
    if a.shape != b.shape:
        raise ValueError(f"images of different sizes: {a.shape} and {b.shape}")
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return PSNR_CAP if mse == 0 else min(PSNR_CAP, 10.0 * math.log10(255.0 ** 2 / mse))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Structural similarity of two uint8 RGB images (mean over channels; windows shrink for tiny images)."""
    from skimage.metrics import structural_similarity

    side = min(a.shape[0], a.shape[1])
    win = min(7, side if side % 2 else side - 1)
    if win < 3:
        raise ValueError(f"images of {a.shape[1]}x{a.shape[0]} are too small for SSIM (3 pixels a side at least)")
    # float32 in (scikit-image computes in the input's float type): 1.5x faster than its float64, equal to ~1e-7
    return float(structural_similarity(a.astype(np.float32), b.astype(np.float32), channel_axis=2, data_range=255,
                                       win_size=win))


def rotation_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (radians) between orientations ``a`` and ``b`` (wxyz quaternions, [..., 4])."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    w = np.sum(a * b, axis=-1)  # the real part of conj(a) * b
    v = (a[..., :1] * b[..., 1:] - b[..., :1] * a[..., 1:] - np.cross(a[..., 1:], b[..., 1:]))
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))


def summary(x: np.ndarray) -> dict[str, Any]:
    """RMSE, mean and max of absolute errors ``x`` over steps (axis 0), and the step of the max."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    if x.size == 0:
        return {"rmse": 0.0, "mean": 0.0, "max": 0.0, "max_step": None}
    k = int(np.argmax(x))
    return {"rmse": float(np.sqrt(np.mean(x ** 2))), "mean": float(np.mean(x)), "max": float(x.flat[k]),
            "max_step": int(np.unravel_index(k, x.shape)[0])}


def first_exceed(series: dict[str, tuple[np.ndarray, float]]) -> dict[str, Any] | None:
    """The first step where any error exceeds its threshold: ``series`` maps a label to (errors per step, with
    any trailing axes, and the threshold). Returns {step, what, value, threshold}, or None if none does."""
    best: dict[str, Any] | None = None
    for label, (err, limit) in series.items():
        err = np.abs(np.asarray(err, dtype=np.float64))
        if err.size == 0:
            continue
        per_step = err.reshape(len(err), -1).max(axis=1)
        over = np.flatnonzero(per_step > limit)
        if len(over) and (best is None or over[0] < best["step"]):
            best = {"step": int(over[0]), "what": label, "value": float(per_step[over[0]]), "threshold": float(limit)}
    return best
