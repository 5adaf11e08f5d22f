"""Noise-injected demonstrations: the noise's statistics and dims, and a collection that executes it, records the
expert's actions, and replays bit for bit from what it executed."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dexvla.data.errors import DexdataError
from dexvla.data.imagesize import ImageSize
from dexvla.data.reader import DexdataReader
from dostwins.collect import CollectConfig, collect
from dostwins.replay.options import ReplayOptions
from dostwins.replay.write import replay_episode
from dostwins.tasks.action_noise import ActionNoise, NoiseSpec, perturbed_dims

SMALL = ImageSize(height=40, width=48)
EE = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


@pytest.mark.parametrize("field, kw", [("sigma", {"sigma": -0.01}), ("sigma", {"sigma": math.nan}),
                                       ("steps", {"sigma": 0.01, "steps": 0}), ("steps", {"steps": math.inf})])
def test_bad_specs_name_the_field(field, kw):
    with pytest.raises(ValueError, match=f"NoiseSpec.{field}"):
        NoiseSpec(**kw)


def test_the_perturbed_dims_are_positions_or_joints():
    assert perturbed_dims(EE, "ee_abs") == [0, 1, 2]
    assert perturbed_dims(EE, "ee_delta") == [0, 1, 2]
    two = [f"{a}/{n}" for a in ("left", "right") for n in EE]
    assert perturbed_dims(two, "ee_abs") == [0, 1, 2, 7, 8, 9]
    assert perturbed_dims([f"j{i}" for i in range(7)] + ["gripper"], "joint") == list(range(7))


def test_the_noise_is_correlated_with_the_asked_spread_and_seeded():
    spec = NoiseSpec(sigma=0.02, steps=8)
    noise = ActionNoise(spec, [0, 1, 2], seed=3)
    a = np.arange(7, dtype=np.float32)
    x = np.stack([noise.apply(a) - a for _ in range(40000)])
    assert np.all(x[:, 3:] == 0)  # orientation and gripper as given
    off = x[200:, :3]  # past the start at zero
    assert off.std(0) == pytest.approx([0.02] * 3, rel=0.08)
    lag1 = [np.corrcoef(off[:-1, d], off[1:, d])[0, 1] for d in range(3)]
    assert lag1 == pytest.approx([math.exp(-1 / 8)] * 3, abs=0.02)
    again = ActionNoise(spec, [0, 1, 2], seed=3)
    other = ActionNoise(spec, [0, 1, 2], seed=4)
    first = [again.apply(a) for _ in range(5)]
    assert np.array_equal(first[4] - a, x[4])
    assert not np.array_equal(other.apply(a), first[0])


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """One pick_cube episode collected with and one without noise, the same seed."""
    root = tmp_path_factory.mktemp("noise")
    out = {}
    for name, spec in (("clean", NoiseSpec()), ("noisy", NoiseSpec(sigma=0.006, steps=6))):
        rep = collect(CollectConfig(task="pick_cube", episodes=1, seed=2, image_size=SMALL, noise=spec), root / name,
                      progress=False)
        assert rep.succeeded == 1, rep.failures
        out[name] = root / name
    return out


def test_a_noisy_collection_records_the_experts_actions_and_what_it_executed(noisy):
    r = DexdataReader(noisy["noisy"])
    assert r.meta.extra["collect"]["action_noise"] == {"sigma": 0.006, "steps": 6.0}
    assert "action_noise" not in DexdataReader(noisy["clean"]).meta.extra["collect"]
    t = r.table(0)
    lines = [t.line(i) for i in range(len(t))]
    action = np.array([ln["action"] for ln in lines])
    executed = np.array([ln["sim"]["executed"] for ln in lines])
    d = executed - action
    assert np.abs(d[:, 3:]).max() < 1e-6 and 0.002 < d[:, :3].std() < 0.012  # orientation and gripper as given
    assert "executed" not in DexdataReader(noisy["clean"]).table(0).line(0)["sim"]
    # the tool went where the noisy actions led, off the clean run's path, and the expert's labels followed it back
    clean = DexdataReader(noisy["clean"]).table(0)
    n = min(len(t), len(clean))
    gap = np.abs(np.asarray(t.state[:n, :3]) - np.asarray(clean.state[:n, :3])).max()
    assert gap > 0.003


def test_a_noisy_episode_replays_bit_for_bit(noisy, tmp_path):
    rep = replay_episode(noisy["noisy"] / "jsonl" / "ep_000000.jsonl", tmp_path,
                         ReplayOptions(mode="actions", html=False))
    assert rep["sim"]["bit_exact"] and rep["sim"]["targets_exact"], rep["sim"]
    assert rep["success"]["replay"] is True


def test_a_bad_executed_action_is_refused_naming_the_line(noisy, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(noisy["noisy"], bad)
    (bad / "jsonl" / "index_cache.json").unlink(missing_ok=True)
    f = bad / "jsonl" / "ep_000000.jsonl"
    lines = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
    lines[4]["sim"]["executed"] = lines[4]["sim"]["executed"][:3]
    f.write_text("".join(json.dumps(x) + "\n" for x in lines))
    with pytest.raises(DexdataError, match=r"ep_000000.jsonl:5: sim.executed must be 7 numbers"):
        replay_episode(f, tmp_path / "out", ReplayOptions(mode="actions", html=False))


def test_a_batch_of_twins_collects_with_noise_too(tmp_path):
    spec = NoiseSpec(sigma=0.006, steps=6)
    rep = collect(CollectConfig(task="pick_cube", episodes=2, seed=2, image_size=SMALL, noise=spec, worlds=2),
                  tmp_path / "b", progress=False)
    assert rep.succeeded == 2, rep.failures
    line = DexdataReader(tmp_path / "b").table(0).line(10)
    assert np.abs(np.subtract(line["sim"]["executed"], line["action"])[:3]).max() > 0


def test_the_cli_refuses_bad_noise_in_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "dostwins", "collect", "--task", "pick_cube",
                        "--out", str(tmp_path / "x"), "--action-noise", "-0.1"], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "NoiseSpec.sigma" in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()
    meta = tmp_path / "y"
    p = subprocess.run([sys.executable, "-m", "dostwins", "collect", "--task", "pick_cube", "--out", str(meta),
                        "--episodes", "1", "--size", "48", "40", "--action-noise", "0.004", "--noise-steps", "5",
                        "--no-sim"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert json.loads((meta / "meta.json").read_text())["collect"]["action_noise"] == {"sigma": 0.004, "steps": 5.0}
