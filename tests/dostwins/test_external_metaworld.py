"""MetaWorld through the submission interface, in its own virtual environment and process (its MuJoCo is not the
twins'): the scripted policies' demonstrations collected into Dexdata, a policy trained on them, and evaluated on
a seeded ``metaworld:`` suite with the records, results and report of a twin suite."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dexvla.data.reader import DexdataReader
from dexvla.data.validate import validate
from dostwins.eval.suites import get_suite
from dostwins.external.side import side_python
from dostwins.external.sideenv import MT10, SideEnv, SideEnvError

pytestmark = pytest.mark.xdist_group("metaworld")  # one worker: the side environment is made once


@pytest.fixture(scope="module")
def python():
    return side_python("metaworld", progress=False)  # setup makes it; the first use otherwise


def dostwins(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dostwins", *args], capture_output=True, text=True, timeout=600)


def test_a_side_episode_is_seeded_and_its_errors_are_one_line(python):
    env = SideEnv("metaworld:reach-v3", image_size=None, benchmark_python=python)
    try:
        a, b = env.reset(seed=7), env.reset(seed=7)
        assert np.array_equal(a["state"], b["state"]) and np.array_equal(a["images"]["corner"], b["images"]["corner"])
        c = env.reset(seed=8)  # the hand starts where it always does; the object and goal do not
        assert not np.array_equal(a["images"]["corner"], c["images"]["corner"])
        obs, _r, term, trunc, info = env.step(env.expert_action())
        assert obs["images"]["corner"].shape == (96, 96, 3) and obs["state"].shape == (4,) and info["steps"] == 1
        with pytest.raises(SideEnvError, match=r"^metaworld:reach-v3: ValueError: action must be 4 finite numbers"):
            env.step(np.array([0.0, np.nan, 0.0, 0.0]))
        env.step(np.zeros(4))  # the worker went on
    finally:
        env.close()
    bad = SideEnv("metaworld:fly-v3", benchmark_python=python)
    try:
        with pytest.raises(SideEnvError, match=r"^metaworld:fly-v3: KeyError: .no MetaWorld task 'fly-v3'"):
            bad.reset(seed=0)
    finally:
        bad.close()
    assert [e.task for e in get_suite("metaworld:mt10").episodes(1)] == [f"metaworld:{t}" for t in MT10]
    with pytest.raises(KeyError, match="names no MetaWorld task"):
        get_suite("metaworld:")


def test_the_benchmarks_process_calls_the_policy_server_with_the_light_client(python):
    """The side process holds a light-client DexClient of the server: its action for its own observation is the one
    this process's client gets for the same observation; the light client's failures arrive as its exceptions."""
    from dexvla.serve.client import DexClient
    from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
    from dexvla.serve.server import PolicyServer, ServeConfig

    spec = ScriptedSpec(state_dim=4, horizon=4, gripper_dims=[3], cameras=["corner"], rate=0.01)
    server = PolicyServer(ScriptedPolicy(spec), ServeConfig(port=0)).start()
    env = SideEnv("metaworld:reach-v3", benchmark_python=python)
    try:
        obs = env.reset(seed=3)
        remote = env.policy_client(server.url, "", 10.0, "sync", None, "side-session")
        local = DexClient(server.url, "sync")
        for _ in range(3):
            a = remote.act()
            np.testing.assert_allclose(a, local.act(obs), rtol=0, atol=1e-6)
            obs = env.step(a)[0]
        remote.close()
        bad = env.policy_client(server.url, "", 10.0, "sync", None, "side-bad")
        server.shutdown()
        with pytest.raises(OSError):
            bad.act()
    finally:
        server.shutdown()
        env.close()


def test_demonstrations_train_a_policy_that_is_scored_on_a_metaworld_suite(python, tmp_path):
    data = tmp_path / "reach"
    res = dostwins("collect", "--task", "metaworld:reach-v3", "--episodes", "2", "--size", "32", "32",
                   "--out", str(data))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "2 episodes written, 0 failed" in res.stdout
    assert validate(data, progress=False).ok
    reader = DexdataReader(data)
    meta = reader.meta
    assert (meta.fps, meta.action_meaning, meta.robot) == (80.0, "command", "sawyer")
    assert meta.state_names == ["hand_x", "hand_y", "hand_z", "gripper"] and meta.action_names[:3] == ["dx", "dy", "dz"]
    assert [c.name for c in meta.cameras] == ["corner"] and "sim" not in reader.table(0).line(0)
    assert meta.extra["collect"]["task"] == "metaworld:reach-v3"

    from dexvla.exp import OFTExp

    exp = OFTExp()
    exp.data.dataset_path, exp.data.num_workers = str(data), 0
    t = exp.trainer
    t.output_dir, t.max_steps, t.save_every, t.batch_size, t.device = str(tmp_path / "run"), 2, 2, 4, "cpu"
    t.progress, t.log_every = False, 1
    exp.model.vlm.image_size, exp.model.horizon = 32, 4
    ckpt = exp.train()

    out = tmp_path / "eval"
    res = dostwins("eval", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes", "2", "--max-steps", "12",
                   "--out", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(r["task"], r["seed"], r["steps"]) for r in records] == [("metaworld:reach-v3", 100000, 12),
                                                                     ("metaworld:reach-v3", 100001, 12)]
    assert all(r["infra_error"] is None for r in records)
    results = json.loads((out / "results.json").read_text())
    assert results["overall"]["episodes"] == 2 and (out / "report.html").exists()
    assert all((out / r["video"]).exists() for r in records)
