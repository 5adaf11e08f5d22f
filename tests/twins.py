"""Small datasets collected in a twin by its scripted expert, for the dexvla tests."""

from __future__ import annotations

from pathlib import Path


def collect_twin(out: Path, task: str = "pick_cube", episodes: int = 3, size: int = 32) -> Path:
    """``episodes`` successful episodes of ``task`` (absolute end-effector targets, size x size views)."""
    from dexvla.data.imagesize import ImageSize
    from dostwins.collect import CollectConfig, collect

    rep = collect(CollectConfig(task=task, controller="ee_abs", episodes=episodes,
                                image_size=ImageSize(height=size, width=size),
                                record_sim=False), out, workers=1, progress=False)
    assert rep.succeeded == episodes, rep.failures
    return out
