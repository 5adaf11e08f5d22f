"""Twin episodes to replay: collected once per session by the scripted expert (small images, ~30 steps)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from dexvla.data.imagesize import ImageSize

SIZE = ImageSize(height=48, width=64)


def _collect(out: Path, controller: str) -> Path:
    from dostwins.collect import CollectConfig, collect

    rep = collect(CollectConfig(task="pick_cube", controller=controller, episodes=1, seed=1, image_size=SIZE),
                  out, progress=False)
    assert rep.succeeded == 1, rep.failures
    return out


@pytest.fixture(scope="session")
def twin_dataset(tmp_path_factory) -> Path:
    """pick_cube on the panda, ee_abs actions, the sim key on every line."""
    return _collect(tmp_path_factory.mktemp("replay") / "pick", "ee_abs")


@pytest.fixture(scope="session")
def joint_dataset(tmp_path_factory) -> Path:
    """pick_cube on the panda recorded with joint targets (the real-robot layout once the twin's keys go)."""
    return _collect(tmp_path_factory.mktemp("replay") / "pick_joint", "joint")


def episode(root: Path) -> Path:
    return root / "jsonl" / "ep_000000.jsonl"


def as_real_robot(src: Path, dst: Path, keep_seed: bool = True) -> Path:
    """A copy of a twin dataset as a real robot's lab would record it: no 'sim' key, no collect section, no
    controller or task in the episode records (meta.json names the robot and the state/action names)."""
    shutil.copytree(src, dst)
    (dst / "jsonl" / "index_cache.json").unlink(missing_ok=True)
    (dst / "collect_log.jsonl").unlink(missing_ok=True)
    for f in (dst / "jsonl").glob("*.jsonl"):
        lines = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
        f.write_text("".join(json.dumps({k: v for k, v in line.items() if k != "sim"}) + "\n" for line in lines))
    meta = json.loads((dst / "meta.json").read_text())
    for k in ("collect", "generator", "scene"):
        meta.pop(k, None)
    (dst / "meta.json").write_text(json.dumps(meta))
    recs = [json.loads(x) for x in (dst / "episodes.jsonl").read_text().splitlines()]
    keep = {"episode", "robot", "action_source"} | ({"seed"} if keep_seed else set())
    (dst / "episodes.jsonl").write_text("".join(json.dumps({k: v for k, v in r.items() if k in keep}) + "\n"
                                                for r in recs))
    return dst


def edit_meta(root: Path, **changes) -> None:
    meta = json.loads((root / "meta.json").read_text())
    for k, v in changes.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    (root / "meta.json").write_text(json.dumps(meta))
    (root / "jsonl" / "index_cache.json").unlink(missing_ok=True)
