"""dexvla test fixtures: a small dataset collected in a twin (pick_cube, scripted expert, absolute EE
targets), made once per test process."""

from __future__ import annotations

from pathlib import Path

import pytest


def collect_twin(out: Path, task: str = "pick_cube", episodes: int = 3, size: int = 32) -> Path:
    from dostwins.collect import CollectConfig, collect

    rep = collect(CollectConfig(task=task, controller="ee_abs", episodes=episodes, image_size=(size, size),
                                record_sim=False), out, workers=1, progress=False)
    assert rep.succeeded == episodes, rep.failures
    return out


@pytest.fixture(scope="session")
def twin_dataset(tmp_path_factory) -> Path:
    return collect_twin(tmp_path_factory.mktemp("twin") / "pick_cube")
