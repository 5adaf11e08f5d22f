"""Evaluation and collection on a batch of twins: the same records and Dexdata as the one-twin paths (the mujoco
backend exactly; mjwarp on Warp's CPU device with the same outcomes), resumable the same way."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dexvla.data.reader import DexdataReader
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.cli import main as dostwins_main
from dostwins.collect import CollectConfig, collect
from dostwins.eval import EvalConfig, evaluate
from dostwins.eval.results import read_records
from dostwins.replay.metrics import psnr

HOLD = {"state_dim": 7, "horizon": 8, "rate": 0.004, "gripper_dims": [6], "gripper": 1.0,
        "cameras": ["front", "wrist"], "camera_size": [32, 32], "controller": "ee_abs"}
FAST = {"episodes": 5, "max_steps": 20}


def _table(results):
    return [(e["seed"], e["success"], e["steps"], e["progress"], e["failure"])
            for e in results["tasks"]["pick_cube"]["table"]]


def test_batched_evaluation_equals_one_twin_and_resumes(tmp_path):
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**HOLD)), ServeConfig(port=0, max_batch=4)).start()
    try:
        one = evaluate(server.url, tmp_path / "one", EvalConfig(**FAST, video=False), progress=False)
        cfg = EvalConfig(**FAST, worlds=3, video=True)  # 5 episodes on 3 worlds: two start as others end
        batched = evaluate(server.url, tmp_path / "batched", cfg, progress=False)
        assert _table(batched) == _table(one)
        assert json.loads((tmp_path / "batched" / "eval.json").read_text())["backend"] == {"name": "mujoco",
                                                                                            "worlds": 3}
        recs = read_records(tmp_path / "batched")
        assert all((tmp_path / "batched" / r["video"]).exists() for r in recs.values())
        # resume: drop two records, run again: only those run, the table is the same
        lines = (tmp_path / "batched" / "episodes.jsonl").read_text().splitlines()
        (tmp_path / "batched" / "episodes.jsonl").write_text("\n".join(lines[:3]) + "\n")
        again = evaluate(server.url, tmp_path / "batched", cfg, progress=False)
        assert _table(again) == _table(one)
    finally:
        server.shutdown()


@pytest.mark.xdist_group("mjwarp")
def test_eval_cli_on_mjwarp_on_the_cpu(tmp_path, capsys):
    """``dostwins eval --backend mjwarp --worlds 4`` on Warp's CPU device: every episode scored, the outcomes of
    the MuJoCo C evaluation (steps, success; progress within float32)."""
    scripted = json.dumps(HOLD)
    base = ["eval", "--scripted", scripted, "--episodes", "4", "--max-steps", "12", "--no-video"]
    assert dostwins_main([*base, "--out", str(tmp_path / "cpu")]) == 0
    assert dostwins_main([*base, "--backend", "mjwarp", "--worlds", "4", "--sim-device", "cpu",
                          "--out", str(tmp_path / "warp")]) == 0
    cpu, warp = (read_records(tmp_path / k) for k in ("cpu", "warp"))
    assert cpu.keys() == warp.keys() and len(cpu) == 4
    for k in cpu:
        assert (warp[k]["steps"], warp[k]["success"], warp[k]["failure"] is None) == \
               (cpu[k]["steps"], cpu[k]["success"], cpu[k]["failure"] is None), k
        assert warp[k]["infra_error"] is None
    assert "wrote" in capsys.readouterr().out


def _episodes(path):
    r = DexdataReader(path)
    return {e.name: (r.table(i).state, r.table(i).action, r.images(i, 2)["images_1"])
            for i, e in enumerate(r.episodes)}


def test_batched_collection_writes_the_same_dexdata(tmp_path):
    """Each run in a process of its own, as a user runs them (a test worker's earlier tests leave it twins, renderers
    and thread pools that a collection's process never has)."""
    base = [sys.executable, "-m", "dostwins", "collect", "--task", "pick_cube", "--episodes", "3", "--size", "32", "32"]
    for name, extra in (("one", []), ("batched", ["--worlds", "2"])):
        res = subprocess.run([*base, *extra, "--out", str(tmp_path / name)], capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 0 and "3 episodes written, 0 failed" in res.stdout, res.stderr[-2000:]
    a, b = _episodes(tmp_path / "one"), _episodes(tmp_path / "batched")
    assert a.keys() == b.keys()
    for e in a:
        for what, x, y in zip(("state", "action", "frames"), a[e], b[e], strict=True):
            gap = np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))
            assert np.array_equal(x, y), (f"{e} {what}: {int((gap > 0).sum())} values differ, the largest by "
                                          f"{gap.max():g}, first at {np.argwhere(gap > 0)[:3].tolist()}")


@pytest.mark.xdist_group("mjwarp")
def test_collect_cli_on_mjwarp_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "warp"
    args = ["collect", "--task", "pick_cube", "--episodes", "2", "--size", "32", "32", "--backend", "mjwarp",
            "--worlds", "2", "--sim-device", "cpu", "--out", str(out)]
    assert dostwins_main(args) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["collect"]["backend"] == "mjwarp"
    assert len(_episodes(out)) == 2
    assert dostwins_main(args) == 0  # resumed: nothing left to do
    assert "0 episodes written, 0 failed (dropped), 2 already done" in capsys.readouterr().out.splitlines()[-1]
    # the views ray traced on the device: the same episodes, frames as the host's OpenGL drew them (mp4 both)
    dev = tmp_path / "warp_cams"
    assert dostwins_main([*args[:-1], str(dev), "--cameras-on-device"]) == 0
    assert json.loads((dev / "meta.json").read_text())["collect"]["cameras"] == "device"
    a, b = DexdataReader(out), DexdataReader(dev)
    for i in range(2):
        np.testing.assert_array_equal(a.table(i).action, b.table(i).action)
        for key, img in a.images(i, 5).items():
            assert psnr(img, b.images(i, 5)[key]) > 24, (i, key)  # 32x32 frames through the video codec
    assert dostwins_main(["collect", "--task", "pick_cube", "--cameras-on-device", "--out", str(tmp_path / "z")]) == 2
    assert "cameras_on_device renders the mjwarp backend's worlds, not 'mujoco''s" in capsys.readouterr().err
    with pytest.raises(ValueError, match="EvalConfig.cameras_on_device renders the mjwarp backend's worlds"):
        EvalConfig(cameras_on_device=True)
    with pytest.raises(SystemExit) as e:
        dostwins_main(["collect", "--task", "pick_cube", "--backend", "bullet", "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "invalid choice: 'bullet'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="CollectConfig.worlds must be >= 1, got 0"):
        CollectConfig(task="pick_cube", worlds=0)
    assert dostwins_main(["collect", "--task", "pick_cube", "--worlds", "2", "--workers", "2",
                          "--out", str(tmp_path / "y")]) == 2
    assert "use workers or worlds, not both" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()
    with pytest.raises(ValueError, match="EvalConfig.workers is 2 with worlds 1 on mjwarp"):
        EvalConfig(workers=2, backend="mjwarp")


def _seed(rng):
    return rng.bit_generator.seed_seq.entropy  # the seed a twin's episode generator was made from


def test_an_evaluation_episode_that_raises_fails_alone_as_on_one_twin(tmp_path, monkeypatch):
    """One world's episode code raises (the policy's answer at episode 1's 6th step; the task's layout at episode
    2's reset, one of three worlds reset together; the task's success check inside the batch's step, episode 3's
    4th): each of those episodes gets the one-twin path's record (an
    evaluator error), the other worlds go on and the freed ones take episodes 3 and 4, all with the outcomes of the
    run without the fault; a resume runs the two again."""
    from dexvla.serve.client import DexClient
    from dostwins.tasks.library import PickCube

    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**HOLD)), ServeConfig(port=0, max_batch=4)).start()
    try:
        evaluate(server.url, tmp_path / "clean", EvalConfig(**FAST, video=False), progress=False)
        clean = read_records(tmp_path / "clean")
        keys = list(clean)
        act, reset = DexClient.act, PickCube.reset

        def broken_act(self, observation, prompt=None):
            if self.client.session.startswith(f"{keys[1]}-") and self.t == 5:
                raise RuntimeError("the chunk could not be read")
            return act(self, observation, prompt)

        def broken_reset(self, env, rng):
            if _seed(rng) == clean[keys[2]]["seed"]:
                raise ValueError("no room for the cube")
            return reset(self, env, rng)

        success = PickCube.success

        def broken_success(self, env):  # inside the batch's step: isolated to its world
            if _seed(env.rng) == clean[keys[3]]["seed"] and env.steps == 4:
                raise KeyError("cube")
            return success(self, env)

        monkeypatch.setattr(DexClient, "act", broken_act)
        monkeypatch.setattr(PickCube, "reset", broken_reset)
        monkeypatch.setattr(PickCube, "success", broken_success)
        evaluate(server.url, tmp_path / "one", EvalConfig(**FAST, video=False), progress=False)
        cfg = EvalConfig(**FAST, worlds=3, video=False)
        evaluate(server.url, tmp_path / "batched", cfg, progress=False)
        one, batched = read_records(tmp_path / "one"), read_records(tmp_path / "batched")
        assert one.keys() == batched.keys() == clean.keys()
        assert batched[keys[1]]["infra_error"] == "evaluator error: RuntimeError: the chunk could not be read"
        assert batched[keys[2]]["infra_error"] == "evaluator error: ValueError: no room for the cube"
        assert batched[keys[3]]["infra_error"] == "evaluator error: KeyError: 'cube'"
        for k in (keys[1], keys[2], keys[3]):
            assert batched[k] == one[k], k  # the whole record: the one-twin path's
        fields = ("seed", "success", "steps", "progress", "failure", "infra_error")
        for k in (keys[0], keys[4]):
            assert [batched[k][f] for f in fields] == [clean[k][f] for f in fields], k
        monkeypatch.undo()  # fixed: a resume runs the two again, and the table is the clean run's
        evaluate(server.url, tmp_path / "batched", cfg, progress=False)
        again = read_records(tmp_path / "batched")
        assert {k: [r[f] for f in fields] for k, r in again.items()} == \
               {k: [r[f] for f in fields] for k, r in clean.items()}
    finally:
        server.shutdown()


def test_a_collection_episode_whose_expert_raises_fails_alone_as_on_one_twin(tmp_path, monkeypatch):
    """Episode 1's expert raises planning its first segment after step 5 (its task's code, which the lone expert and
    the batch's experts run per world) and episode 2's success check inside the batch's step at its 3rd: each is
    logged as the one-twin path logs it, and the batch's other world records episode 0 as the run without the fault
    does."""
    from dostwins.tasks.expert import Expert

    kw = {"task": "pick_cube", "episodes": 3, "image_size": ImageSize(height=32, width=32)}
    collect(CollectConfig(**kw), tmp_path / "clean", progress=False)
    next_plan = Expert.next_plan

    def broken_plan(self):
        if _seed(self.env.rng) == 1 and self.env.steps >= 5:
            raise RuntimeError("no IK solution")
        return next_plan(self)

    from dostwins.tasks.library import PickCube

    success = PickCube.success

    def broken_success(self, env):  # inside the batch's step: isolated to its world
        if _seed(env.rng) == 2 and env.steps == 3:
            raise ZeroDivisionError("no cube height")
        return success(self, env)

    monkeypatch.setattr(Expert, "next_plan", broken_plan)
    monkeypatch.setattr(PickCube, "success", broken_success)
    collect(CollectConfig(**kw), tmp_path / "one", progress=False)
    rep = collect(CollectConfig(**kw, worlds=2), tmp_path / "batched", progress=False)
    assert (rep.succeeded, rep.failed) == (1, 2)
    assert sorted(rep.failures, key=lambda f: f["index"]) == [
        {"index": 1, "seed": 1, "reason": "RuntimeError: no IK solution"},
        {"index": 2, "seed": 2, "reason": "ZeroDivisionError: no cube height"}]
    log = {k: [json.loads(x) for x in (tmp_path / k / "collect_log.jsonl").read_text().splitlines()]
           for k in ("one", "batched")}
    for index in (1, 2):
        assert [x for x in log["batched"] if x["index"] == index] == [x for x in log["one"] if x["index"] == index]
    clean, batched = _episodes(tmp_path / "clean"), _episodes(tmp_path / "batched")
    assert batched.keys() == {"ep_000000"}
    for e in batched:
        assert all(np.array_equal(x, y) for x, y in zip(clean[e], batched[e], strict=True)), e


def test_a_failing_batch_step_ends_the_run_in_one_line(tmp_path, monkeypatch):
    """The physics of all worlds raising is no one episode's failure: the run stops, saying so on one line."""
    from dostwins.sim.physics import MujocoPhysics

    def broken(self, substeps, ids=None):
        raise FloatingPointError("nan in qacc\nat world 1")

    monkeypatch.setattr(MujocoPhysics, "advance", broken)
    why = r"FloatingPointError: nan in qacc$"
    with pytest.raises(RuntimeError, match=r"^pick_cube: the step of a batch of 2 worlds on mujoco failed \(2 "
                                           r"episodes running, not logged: a re-run retries them\): " + why):
        collect(CollectConfig(task="pick_cube", episodes=2, worlds=2, image_size=ImageSize(height=32, width=32)),
                tmp_path / "c", progress=False)
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**HOLD)), ServeConfig(port=0, max_batch=4)).start()
    try:
        with pytest.raises(RuntimeError, match=r"^pick_cube: the step of a batch of 2 worlds on mujoco failed \(2 "
                                               r"episodes running, not recorded: a resume runs them again\): " + why):
            evaluate(server.url, tmp_path / "e", EvalConfig(episodes=2, max_steps=4, worlds=2, video=False),
                     progress=False)
    finally:
        server.shutdown()
    assert not read_records(tmp_path / "e")
