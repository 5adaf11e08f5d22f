"""``replay.mp4``: per camera one row of recorded | twin | difference, the cameras stacked, one frame per step.

The difference is the per-pixel absolute difference of the two frames, scaled by :data:`DIFF_GAIN` (so a gap
of 32 grey levels shows white), in colour: a uniform grey means a brightness gap, colour fringes a misplaced
edge. Rows narrower than the widest are padded with black.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dexvla.data.imagesize import ImageSize

VIDEO_FILE = "replay.mp4"
DIFF_GAIN = 8


def difference(recorded: np.ndarray, twin: np.ndarray) -> np.ndarray:
    """|recorded - twin| x DIFF_GAIN, as uint8 RGB."""
    d = np.abs(recorded.astype(np.int16) - twin.astype(np.int16)) * DIFF_GAIN
    return np.clip(d, 0, 255).astype(np.uint8)


def mosaic(recorded: dict[str, np.ndarray], twin: dict[str, np.ndarray], cameras: list[str]) -> np.ndarray:
    """One frame of the replay video: a row per camera (recorded | twin | difference)."""
    rows = [np.concatenate([recorded[c], twin[c], difference(recorded[c], twin[c])], axis=1) for c in cameras]
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)


def mosaic_size(sizes: list[ImageSize]) -> ImageSize:
    return ImageSize(height=sum(s.height for s in sizes), width=max(3 * s.width for s in sizes))


class ReplayVideo:
    """A sink of the replay loop writing ``replay.mp4``."""

    def __init__(self, path: Path, cameras: dict[str, ImageSize], fps: float):
        from dexvla.data.video import VideoEncoder

        self.path = Path(path)
        self.cameras = list(cameras)
        size = mosaic_size(list(cameras.values()))
        self._enc = VideoEncoder(self.path, size.width, size.height, fps)

    def step(self, t: int, recorded: dict[str, np.ndarray], twin: dict[str, np.ndarray]) -> None:
        self._enc.write(mosaic(recorded, twin, self.cameras))

    def close(self) -> None:
        self._enc.close()
