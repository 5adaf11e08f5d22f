"""Evaluation and collection as Ray tasks (``--ray``) on a local Ray cluster the tests start (a head and its worker
processes on this machine; the slow test: a head and two worker nodes): the records and Dexdata of the other
paths, a worker killed mid-episode re-running that episode once (counted in ``infra_retries``), and the refusals.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import ray

from dexvla.data.imagesize import ImageSize
from dexvla.data.reader import DexdataReader
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.cli import main as dostwins_main
from dostwins.collect import CollectConfig, collect
from dostwins.eval import EvalConfig, ServerProcess, evaluate
from dostwins.eval.results import EPISODES_FILE, read_records
from dostwins.ray_fanout import ATTEMPTS_PREFIX

HOLD = {"state_dim": 7, "horizon": 8, "rate": 0.004, "gripper_dims": [6], "gripper": 1.0,
        "cameras": ["front", "wrist"], "camera_size": [32, 32], "controller": "ee_abs"}
FAST = {"episodes": 4, "max_steps": 24, "video": False}  # 3 chunks per episode


@pytest.fixture(scope="module")
def _ray_module():
    yield
    ray.shutdown()


@pytest.fixture
def local_ray(_ray_module):
    """A local Ray instance (a head and 2 CPUs' worker processes), started once for the module's tests."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, logging_level=logging.WARNING)


def _table(out):
    recs = read_records(out)
    return sorted((r["seed"], r["success"], r["steps"], r["progress"], r["failure"], r["infra_error"],
                   r["infra_retries"]) for r in recs.values())


def _lines(out):
    return [json.loads(line) for line in (out / EPISODES_FILE).read_text().splitlines()]


def test_ray_evaluation_gives_the_one_process_records_and_resumes(local_ray, tmp_path):
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**HOLD)), ServeConfig(port=0)).start()
    try:
        one = evaluate(server.url, tmp_path / "one", EvalConfig(**FAST), progress=False)
        cfg = EvalConfig(**{**FAST, "video": True}, ray="")
        on_ray = evaluate(server.url, tmp_path / "ray", cfg, progress=False)
        assert _table(tmp_path / "ray") == _table(tmp_path / "one") and len(_lines(tmp_path / "ray")) == 4
        assert on_ray["overall"]["infra_retries"] == one["overall"]["infra_retries"] == 0
        assert on_ray["tasks"]["pick_cube"]["table"] == [{**r, "video": r2["video"]} for r, r2 in
                                                         zip(one["tasks"]["pick_cube"]["table"],
                                                             on_ray["tasks"]["pick_cube"]["table"], strict=True)]
        # the videos a worker wrote came back to the driver's folder
        from dexvla.data.video import VideoDecoder

        videos = [r["video"] for r in read_records(tmp_path / "ray").values()]
        assert len(videos) == 4 and all(len(VideoDecoder(tmp_path / "ray" / v)) == 24 for v in videos)
        # resume: two records dropped, only those run again
        lines = (tmp_path / "ray" / EPISODES_FILE).read_text().splitlines()
        (tmp_path / "ray" / EPISODES_FILE).write_text("\n".join(lines[:2]) + "\n")
        evaluate(server.url, tmp_path / "ray", cfg, progress=False)
        assert _table(tmp_path / "ray") == _table(tmp_path / "one") and len(_lines(tmp_path / "ray")) == 4
    finally:
        server.shutdown()


def _attempt_names():
    return {(a["name"], a["namespace"]) for a in ray.util.list_named_actors(all_namespaces=True)
            if a["name"].startswith(ATTEMPTS_PREFIX)}


def _first_attempt(before, timeout=60.0):
    """(episode key, pid, node id) of the first attempt that the run's Attempts actor (one not in ``before``)
    registers."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        new = _attempt_names() - before
        if new:
            name, namespace = new.pop()
            attempts = ray.get_actor(name, namespace=namespace)
            while time.monotonic() < deadline:
                started = ray.get(attempts.all.remote())
                if started:
                    key, [(pid, node)] = next(iter(started.items()))
                    return key, pid, node
                time.sleep(0.02)
        time.sleep(0.05)
    raise AssertionError("no attempt registered")


def test_a_worker_killed_mid_episode_runs_that_episode_again_once(local_ray, tmp_path):
    """The task reports its pid (the run's Attempts actor); the test SIGKILLs that worker while its episode runs:
    Ray runs the task again, the episode is recorded once, with its one-process record and one infra retry."""
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**{**HOLD, "latency_s": 0.1})), ServeConfig(port=0)).start()
    quick = {"episodes": 3, "max_steps": 40, "video": False}  # 5 chunks of 0.1 s per episode
    try:
        evaluate(server.url, tmp_path / "one", EvalConfig(**quick), progress=False)
        done: dict = {}
        run = threading.Thread(target=lambda: done.update(results=evaluate(
            server.url, tmp_path / "ray", EvalConfig(**quick, ray=""), progress=False)))
        before = _attempt_names()
        run.start()
        key, pid, _node = _first_attempt(before)
        time.sleep(0.4)  # into its episode (a fresh worker builds its twin first: well over 0.4 s in all)
        assert key not in read_records(tmp_path / "ray")
        os.kill(pid, signal.SIGKILL)
        run.join(120)
        assert not run.is_alive()
    finally:
        server.shutdown()
    lines = _lines(tmp_path / "ray")
    assert sorted(r["key"] for r in lines) == sorted(read_records(tmp_path / "one"))  # each episode once
    recs = read_records(tmp_path / "ray")
    assert recs[key]["infra_retries"] == 1 and recs[key]["infra_error"] is None and recs[key]["steps"] == 40
    assert sum(r["infra_retries"] for r in recs.values()) == 1
    assert done["results"]["overall"]["infra_retries"] == 1
    assert done["results"]["tasks"]["pick_cube"]["infra_retries"] == 1
    assert json.loads((tmp_path / "ray" / "results.json").read_text())["overall"]["infra_retries"] == 1
    # apart from the retry count, the records of one process
    assert [t[:-1] for t in _table(tmp_path / "ray")] == [t[:-1] for t in _table(tmp_path / "one")]


def _dexdata(path):
    r = DexdataReader(path)
    return {e.name: (r.table(i).state, r.table(i).action, r.images(i, 2)["images_1"]) for i, e in enumerate(r.episodes)}


def test_ray_collection_writes_the_dexdata_of_one_worker(local_ray, tmp_path):
    kw = {"task": "pick_cube", "episodes": 2, "image_size": ImageSize(height=32, width=32)}
    one = collect(CollectConfig(**kw), tmp_path / "one", progress=False)
    rep = collect(CollectConfig(**kw), tmp_path / "ray", progress=False, ray="")
    assert rep.succeeded == one.succeeded == 2 and rep.infra_retries == 0
    a, b = _dexdata(tmp_path / "one"), _dexdata(tmp_path / "ray")
    assert a.keys() == b.keys()
    for e in a:
        assert all(np.array_equal(x, y) for x, y in zip(a[e], b[e], strict=True)), e  # states, actions, frames
    videos = [str(p.relative_to(tmp_path / "one")) for p in (tmp_path / "one").rglob("*.mp4")]
    assert len(videos) == 4
    for rel in ("meta.json", *(f"jsonl/{e}.jsonl" for e in a), *videos):
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "ray" / rel).read_bytes(), rel
    # the episodes' records, in the order they were committed (as they finished, as with worker processes)
    assert sorted((tmp_path / "one" / "episodes.jsonl").read_text().splitlines()) == \
        sorted((tmp_path / "ray" / "episodes.jsonl").read_text().splitlines())
    assert not list((tmp_path / "ray").glob(".collect-*"))  # the driver's scratch of the workers' videos is gone
    log = [json.loads(line) for line in (tmp_path / "ray" / "collect_log.jsonl").read_text().splitlines()]
    assert sorted((r["index"], r["success"], r["infra_retries"]) for r in log) == [(0, True, 0), (1, True, 0)]


def test_a_served_submission_runs_in_policy_actors(local_ray, tmp_path):
    """A submission the evaluator serves (here --scripted) is served on Ray by actors (one per CPU slot without GPUs),
    each a ServerProcess on its node: the records of the one-process path."""
    scripted = ["--scripted", json.dumps(HOLD)]
    quick = {**FAST, "episodes": 2}
    with ServerProcess(scripted) as server:
        evaluate(server, tmp_path / "one", EvalConfig(**quick), progress=False)
    server = ServerProcess(scripted, log_path=tmp_path / "server.log")
    try:
        evaluate(server, tmp_path / "ray", EvalConfig(**quick, ray=""), progress=False)
    finally:
        server.stop()
    assert _table(tmp_path / "ray") == _table(tmp_path / "one")
    urls = {r["url"] for r in read_records(tmp_path / "ray").values()}
    assert all(not u.startswith("http://127.0.0.1") for u in urls)  # the actors' servers, on the node's address
    assert sorted(p.name for p in tmp_path.glob("server-ray*.log")) == ["server-ray0.log", "server-ray1.log"]


def test_ray_is_refused_with_workers_or_worlds_in_one_line(tmp_path, capsys):
    base = ["eval", "--scripted", json.dumps(HOLD), "--episodes", "1", "--out", str(tmp_path / "e")]
    cases = [([*base, "--ray", "--workers", "2"], "--ray runs every episode as a Ray task with a twin of its own: "
                                                  "drop --workers 2"),
             (["collect", "--task", "pick_cube", "--out", str(tmp_path / "c"), "--ray", "--worlds", "3"],
              "drop --worlds 3"),
             ([*base, "--ray", "--backend", "mjwarp"], "drop --backend mjwarp"),
             ([*base, "--ray-cpus", "2"], "--ray-cpus goes with --ray"),
             ([*base, "--ray", "127.0.0.1:6379", "--ray-cpus", "2"], "the cluster at 127.0.0.1:6379 has its own")]
    for argv, said in cases:
        assert dostwins_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1 and err.startswith("error: "), err
    assert not (tmp_path / "e").exists() and not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="EvalConfig.ray with workers 2"):
        EvalConfig(ray="", workers=2)
    with pytest.raises(ValueError, match="use ray, workers or worlds"):
        collect(CollectConfig(task="pick_cube", worlds=2), tmp_path / "d", ray="")


def test_the_cli_imports_ray_only_on_the_ray_path():
    code = ("import sys; from dostwins.cli import build_parser; build_parser().parse_args(['eval', 'x', '--ray']); "
            "import dostwins.eval.runner, dostwins.collect; assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow
def test_the_cli_starts_a_local_ray_instance(tmp_path, capsys):
    """``--ray`` without ADDRESS (in a child process: this one may hold the tests' instance) for eval and collect."""
    dostwins = [sys.executable, "-m", "dostwins.cli"]
    e = subprocess.run([*dostwins, "eval", "--scripted", json.dumps(HOLD), "--episodes", "2", "--max-steps", "16",
                        "--out", str(tmp_path / "e"), "--ray", "--ray-cpus", "1"], capture_output=True, text=True)
    assert e.returncode == 0, e.stderr
    assert len(_lines(tmp_path / "e")) == 2 and "wrote" in e.stdout
    c = subprocess.run([*dostwins, "collect", "--task", "pick_cube", "--episodes", "2", "--size", "32", "32",
                        "--out", str(tmp_path / "c"), "--ray", "--ray-cpus", "2"], capture_output=True, text=True)
    assert c.returncode == 0, c.stderr
    assert "2 episodes written, 0 failed (dropped), 0 already done" in c.stdout


@pytest.mark.slow
def test_a_node_lost_mid_episode_runs_that_episode_on_another(tmp_path):
    """A cluster of a head (no CPUs: tasks run on the workers) and two worker nodes; the node running the first
    episode is removed mid-episode: that episode runs on the other node, once recorded, one infra retry."""
    from ray.cluster_utils import Cluster

    ray.shutdown()  # this process may hold the module's instance: the cluster's driver instead
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False,
                                                            "object_store_memory": 100 * 2**20})
    nodes = [cluster.add_node(num_cpus=1, object_store_memory=100 * 2**20) for _ in range(2)]
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**{**HOLD, "latency_s": 0.1})), ServeConfig(port=0)).start()
    quick = {"episodes": 3, "max_steps": 40, "video": False}
    try:
        ray.init(address=cluster.address, logging_level=logging.WARNING)
        cluster.wait_for_nodes()
        evaluate(server.url, tmp_path / "one", EvalConfig(**quick), progress=False)
        done: dict = {}
        run = threading.Thread(target=lambda: done.update(results=evaluate(
            server.url, tmp_path / "ray", EvalConfig(**quick, ray=cluster.address), progress=False)))
        before = _attempt_names()
        run.start()
        key, _pid, node_id = _first_attempt(before)
        time.sleep(0.4)
        cluster.remove_node(next(n for n in nodes if n.node_id == node_id))
        run.join(180)
        assert not run.is_alive()
        assert sorted(r["key"] for r in _lines(tmp_path / "ray")) == sorted(read_records(tmp_path / "one"))
        recs = read_records(tmp_path / "ray")
        assert recs[key]["infra_retries"] >= 1 and recs[key]["infra_error"] is None
        assert [t[:-1] for t in _table(tmp_path / "ray")] == [t[:-1] for t in _table(tmp_path / "one")]
        assert done["results"]["overall"]["infra_retries"] == sum(r["infra_retries"] for r in recs.values())
    finally:
        server.shutdown()
        ray.shutdown()
        cluster.shutdown()
