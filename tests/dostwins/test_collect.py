"""`dostwins collect`: datasets that validate, resume, dropped failures, worker processes, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from dexvla.data.errors import DexdataError
from dexvla.data.imagesize import ImageSize
from dexvla.data.reader import DexdataReader
from dexvla.data.validate import validate
from dostwins.collect import CollectConfig, collect
from dostwins.tasks.library import PickCube

SMALL = ImageSize(height=40, width=48)


def test_collect_writes_a_valid_dataset_and_resumes(tmp_path):
    out = tmp_path / "pick"
    cfg = CollectConfig(task="pick_cube", episodes=2, seed=5, image_size=SMALL)
    rep = collect(cfg, out, workers=2, progress=False)
    assert (rep.succeeded, rep.failed, rep.skipped) == (2, 0, 0)
    rv = validate(out, progress=False)
    assert rv.ok, [str(p) for p in rv.problems]
    r = DexdataReader(out)
    assert [e.name for e in r.episodes] == ["ep_000000", "ep_000001"]
    m = r.meta
    assert m.state_names == ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    # the default controller, ee_abs: absolute tool poses, as the state reads
    assert m.action_names == m.state_names and m.non_delta_dims == [6] and m.periodic_dims == [3, 4, 5]
    assert [c.name for c in m.cameras] == ["front", "wrist"] and m.cameras[0].size == SMALL
    assert m.action_meaning == "absolute" and "action_meaning" not in m.extra and m.episodes["ep_000001"]["seed"] == 6
    t = r.table(0)
    assert t.action_stored and "cube" in t.prompts[0]
    line = t.line(3)
    assert set(line["sim"]) >= {"qpos", "qvel", "ctrl", "ee", "objects", "state"}
    img = r.images(0, 3)["images_1"]
    assert img.shape == (40, 48, 3) and img.std() > 5
    # the last frames hold the cube up: the recorded episode ends in success
    assert line["sim"]["objects"]["cube"][2] < t.line(len(t) - 1)["sim"]["objects"]["cube"][2] - 0.03
    rep = collect(CollectConfig(task="pick_cube", episodes=3, seed=5, image_size=SMALL), out, progress=False)
    assert (rep.succeeded, rep.skipped) == (1, 2)
    assert DexdataReader(out).num_episodes == 3


def test_failed_expert_episodes_are_counted_not_written(tmp_path, monkeypatch):
    monkeypatch.setattr(PickCube, "horizon", 6)  # too short for the expert to lift the cube
    out = tmp_path / "short"
    rep = collect(CollectConfig(task="pick_cube", episodes=2, image_size=SMALL), out, progress=False)
    assert (rep.succeeded, rep.failed) == (0, 2)
    assert rep.failures[0]["reason"].startswith("the expert did not succeed")
    log = [json.loads(x) for x in (out / "collect_log.jsonl").read_text().splitlines()]
    assert [x["success"] for x in log] == [False, False]
    assert not list((out / "jsonl").glob("*.jsonl"))
    rep = collect(CollectConfig(task="pick_cube", episodes=2, image_size=SMALL), out, progress=False)
    assert (rep.attempted, rep.skipped) == (0, 2)  # not retried


def test_a_different_run_into_the_same_folder_is_refused(tmp_path):
    out = tmp_path / "d"
    collect(CollectConfig(task="pick_cube", episodes=1, image_size=SMALL), out, progress=False)
    with pytest.raises(DexdataError, match="was collected with"):
        collect(CollectConfig(task="pick_cube", episodes=1, controller="joint", image_size=SMALL), out,
                progress=False)


def test_joint_controller_datasets_train_with_delta_transforms(tmp_path):
    from dexvla.data.stats import compute_norm_stats

    out = tmp_path / "joint"
    collect(CollectConfig(task="pick_cube", robot="widowx", controller="joint", episodes=1, image_size=SMALL),
            out, progress=False)
    r = DexdataReader(out)
    assert r.meta.action_names[:2] == ["joint_0", "joint_1"] and r.meta.action_meaning == "absolute"
    ns = compute_norm_stats(r, "delta", horizon=4, progress=False)
    assert np.all(np.isfinite(ns.stats["action"].q99))


def test_collect_in_splat_mode(tmp_path):
    """--render-mode splat: every camera renders gaussian splats (made from the meshes here); the dataset
    records the mode, and a run in another mode is refused in the same folder."""
    collect(CollectConfig(task="pick_cube", episodes=1, image_size=SMALL), tmp_path / "mesh", progress=False)
    out = tmp_path / "splat"
    rep = collect(CollectConfig(task="pick_cube", episodes=1, image_size=SMALL, render_mode="splat"), out,
                  progress=False)
    assert rep.succeeded == 1
    r = DexdataReader(out)
    assert r.meta.extra["collect"]["render_mode"] == "splat"
    splat = r.images(0, 0)["images_1"].astype(float)
    mesh = DexdataReader(tmp_path / "mesh").images(0, 0)["images_1"].astype(float)
    # another renderer (not bit-identical), which draws the scene as the mesh renderer does (render/surfels.py)
    assert 0 < np.abs(splat - mesh).mean() < 3
    with pytest.raises(DexdataError, match="was collected with"):
        collect(CollectConfig(task="pick_cube", episodes=2, image_size=SMALL), out, progress=False)


def test_cli(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "dostwins", *a], capture_output=True, text=True,  # noqa: E731
                                    timeout=300)
    res = run("tasks")
    assert res.stdout.split() == ["aloha_handover", "fruits_in_basket", "pick_cube", "push_buttons", "set_plates",
                                  "stack_cube"]
    res = run("robots")
    assert res.stdout.split() == ["aloha", "panda", "ur5e", "widowx"]
    assert "Franka" in run("robots", "-v").stdout and "needs memory" in run("tasks", "-v").stdout
    out = tmp_path / "c"
    res = run("collect", "--task", "pick_cube", "--episodes", "2", "--controller", "ee_delta", "--no-sim", "--out",
              str(out), "--size", "48", "40")
    assert res.returncode == 0, res.stderr
    assert "2 episodes written, 0 failed" in res.stdout
    # off a terminal, plain progress lines (not a bar, not silence): at the start, the first episode, the end
    lines = res.stderr.splitlines()
    assert lines[0] == "collect pick_cube: 0/2 episodes done, 2 to run", res.stderr
    assert lines[1].startswith("collect pick_cube: 1/2 episodes (1 written, 0 failed), ") and "episodes/min" in lines[1]
    assert lines[2].startswith("collect pick_cube: 2/2 episodes (2 written, 0 failed), ") and "\r" not in res.stderr
    meta = json.loads((out / "meta.json").read_text())  # --size W H, as everywhere
    assert [(c["width"], c["height"]) for c in meta["cameras"]] == [(48, 40), (48, 40)]
    assert meta["collect"]["image_size"] == [48, 40]  # the order this file has always held
    # the dataset says its actions are deltas, and the stats refuse to difference them again
    assert meta["action_meaning"] == "delta" and meta["action_names"][:3] == ["dx", "dy", "dz"]
    dexvla = [sys.executable, "-m", "dexvla", "data", "stats", str(out)]
    res = subprocess.run([*dexvla, "--action-mode", "delta"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert res.stderr.startswith(f"error: {out / 'meta.json'}: action_meaning is 'delta'")
    assert "use action mode auto or absolute" in res.stderr and not (out / "norm_stats.json").exists()
    res = subprocess.run(dexvla, capture_output=True, text=True, timeout=300)  # auto: the deltas as stored
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "norm_stats.json").read_text())["action_mode"] == "absolute"
    res = run("collect", "--task", "fly", "--episodes", "1", "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and res.stderr.startswith("error: no task 'fly'") and "Traceback" not in res.stderr


def test_two_runs_in_one_process_use_their_own_settings(tmp_path):
    collect(CollectConfig(task="pick_cube", episodes=1, image_size=SMALL), tmp_path / "a", progress=False)
    collect(CollectConfig(task="pick_cube", robot="widowx", controller="joint", episodes=1, image_size=SMALL),
            tmp_path / "b", progress=False)
    r = DexdataReader(tmp_path / "b")
    assert r.meta.robot == "widowx" and r.meta.episodes["ep_000000"]["robot"] == "widowx"
    line = r.table(0).line(0)
    assert len(line["sim"]["qpos"]) == 15  # the WidowX scene (8 robot + 7 cube), not the Panda's 16
    np.testing.assert_allclose(line["state"][:6], line["sim"]["qpos"][:6], atol=1e-6)  # joint states
    assert len(line["sim"]["target"]) == 7  # the targets this line's action became (6 joints + gripper)
    np.testing.assert_allclose(line["sim"]["target"][:6], line["action"][:6], atol=1e-6)


def test_crashes_are_retried_and_a_torn_log_is_repaired(tmp_path):
    out = tmp_path / "r"
    collect(CollectConfig(task="pick_cube", episodes=1, image_size=SMALL), out, progress=False)
    log = out / "collect_log.jsonl"
    with open(log, "a") as f:
        f.write(json.dumps({"index": 1, "seed": 1, "success": False, "reason": "RuntimeError: EGL went away"}) + "\n")
        f.write('{"index": 2, "se')  # killed while appending
    rep = collect(CollectConfig(task="pick_cube", episodes=3, image_size=SMALL), out, progress=False)
    assert (rep.skipped, rep.succeeded) == (1, 2)  # the crash (1) and the torn record (2) are done again
    assert [json.loads(x)["index"] for x in log.read_text().splitlines()] == [0, 1, 1, 2]
    assert DexdataReader(out).num_episodes == 3


def test_changing_the_seed_of_a_run_is_refused(tmp_path):
    out = tmp_path / "s"
    collect(CollectConfig(task="pick_cube", episodes=1, seed=0, image_size=SMALL), out, progress=False)
    with pytest.raises(DexdataError, match="'seed': 0"):
        collect(CollectConfig(task="pick_cube", episodes=2, seed=7, image_size=SMALL), out, progress=False)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        collect(CollectConfig(task="pick_cube", episodes=1, seed=-1), tmp_path / "neg", progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        collect(CollectConfig(task="pick_cube", episodes=1), tmp_path / "file", progress=False)


def _alive(procs: list[psutil.Process]) -> list[psutil.Process]:
    out = []
    for p in procs:
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def test_workers_die_with_a_killed_parent(tmp_path):
    """SIGKILL of `dostwins collect --workers 2` mid-episode: its workers and the multiprocessing resource
    tracker go too, within seconds (the workers used to live on, blocked on the pool's queues, and kept the
    tracker alive)."""
    out = tmp_path / "k"
    proc = subprocess.Popen([sys.executable, "-m", "dostwins", "collect", "--task", "pick_cube", "--episodes", "4",
                             "--workers", "2", "--size", "32", "32", "--no-sim", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    descendants: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 120
        # both workers are inside an episode once their scratch folders exist (run_episode makes them)
        while len(list(out.glob(".collect-*/ep*"))) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "the workers never started an episode"
            time.sleep(0.05)
        descendants = parent.children(recursive=True)
        workers = [p for p in descendants if "--multiprocessing-fork" in p.cmdline()]
        assert len(workers) == 2, [p.cmdline() for p in descendants]  # and the resource tracker
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10  # they go within about a second; without the watchdog, never
        while _alive(descendants) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(descendants), [p.cmdline() for p in _alive(descendants)]
    finally:
        for p in [parent, *_alive(descendants)]:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        proc.wait(timeout=10)


def test_the_cli_takes_its_defaults_and_choices_from_the_configs():
    from dostwins.cli import build_parser
    from dostwins.eval.runner import EvalConfig
    from dostwins.robots.controllers import CONTROLLERS

    args = build_parser().parse_args(["collect", "--task", "pick_cube", "--out", "x"])
    c = CollectConfig(task="pick_cube")
    assert (args.controller, args.episodes, args.seed) == (c.controller, c.episodes, c.seed)
    args = build_parser().parse_args(["eval", "http://x:1"])
    d = EvalConfig()
    assert (args.suite, args.scheme, args.controller, args.max_steps, args.episodes) == (
        d.suite, d.scheme, d.controller, d.max_steps, d.episodes)
    assert args.workers is None  # resolved when run: EvalConfig.workers, or 2 per server with --gpus / --servers
    for cmd in (["collect", "--task", "t", "--out", "x"], ["eval", "http://x:1"]):
        for name in CONTROLLERS:  # every registered controller, and only those
            assert build_parser().parse_args([*cmd, "--controller", name]).controller == name
        with pytest.raises(SystemExit):
            build_parser().parse_args([*cmd, "--controller", "ee_vel"])
