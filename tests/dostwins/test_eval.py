"""The evaluator against real policy servers (scripted policies in child processes or threads) on real twin
episodes: records and resume, isolation from crashing / hanging / garbage-answering policies, restarts of a
server it owns, results with Wilson intervals, the report and compare."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from dexvla.data.imagesize import ImageSize
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.cli import main as dostwins_main
from dostwins.eval import EvalConfig, ServerProcess, evaluate, get_suite, wilson
from dostwins.eval.results import read_records

HOLD = {"state_dim": 7, "horizon": 8, "rate": 0.0, "gripper_dims": [6], "gripper": 1.0, "cameras": ["front", "wrist"],
        "camera_size": [32, 32], "controller": "ee_abs"}
FAST = {"episodes": 4, "max_steps": 24, "video": False}  # 3 chunks per episode


def spec(**kw) -> ScriptedSpec:
    return ScriptedSpec(**{**HOLD, **kw})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_process(port: int, **kw) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "dexvla", "serve", "--port", str(port), "--scripted",
                             json.dumps({**HOLD, **kw})], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout.readline().startswith("serving")
    return proc


def failures(out):
    recs = read_records(out)
    return {r["seed"] - 100_000: (r["failure"] or "").split(":")[0] for r in recs.values()}


def test_wilson_interval():
    assert wilson(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-4)
    assert wilson(20, 20) == pytest.approx((0.83887, 1.0), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_suites_are_fixed_up_front():
    a, b = get_suite("tabletop").episodes(), get_suite("tabletop").episodes()
    assert a == b and len(a) == 100 and len({e.key for e in a}) == 100
    assert [e.seed for e in get_suite("demo").episodes(3, seed=7)] == [7, 8, 9]
    with pytest.raises(KeyError, match="no suite 'nope'"):
        get_suite("nope")


def test_a_suite_of_named_tasks():
    eps = get_suite("task:stack_cube,pick_cube/ur5e").episodes()
    assert [(e.task, e.robot, e.scene) for e in eps[::20]] == [("stack_cube", "panda", ""), ("pick_cube", "ur5e", "")]
    assert len(eps) == 40 and eps[0].seed == eps[20].seed == 100_000
    assert len(get_suite("task:push_buttons").episodes(5)) == 5
    with pytest.raises(KeyError, match="no task 'nope'"):
        get_suite("task:nope")
    with pytest.raises(KeyError, match="runs on aloha, not 'panda'"):
        get_suite("task:aloha_handover/panda")
    with pytest.raises(KeyError, match="names no task"):
        get_suite("task:")


def test_a_task_suite_from_the_command_line_lands_in_its_own_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = dostwins_main(["eval", "--scripted", json.dumps(HOLD), "--suite", "task:stack_cube", "--episodes", "1",
                        "--max-steps", "2", "--no-video"])
    assert rc == 0
    (rec,) = read_records(tmp_path / "eval" / "task_stack_cube").values()
    assert rec["task"] == "stack_cube" and rec["robot"] == "panda" and rec["seed"] == 100_000


def test_url_server_gone_with_two_workers_is_not_the_policys_failure(tmp_path):
    """A URL's server that dies at its first chunk, episodes on two workers: whichever way each episode meets the
    dead server (mid-episode, at its start, or not attempted), none is scored and all run again on resume. (One
    worker, the CLI's exit status and the resume itself: test_eval_hardening.py.)"""
    port = free_port()
    proc = serve_process(port, fault="crash", fault_after=0)
    try:
        results = evaluate(f"http://127.0.0.1:{port}", tmp_path, EvalConfig(**FAST, workers=2, connect_timeout=1.0),
                           progress=False)
    finally:
        proc.kill()
        proc.wait()
    recs = read_records(tmp_path).values()
    assert len(recs) == 4 and all(r["failure"] is None for r in recs)
    assert {(r["infra_error"] or "").split(":")[0] for r in recs} <= {"connection lost", "unreachable"}
    assert results["overall"]["episodes"] == 0 and results["overall"]["not_run"]["episodes"] == 4


def test_owned_server_is_restarted_after_a_crash_and_a_hang(tmp_path):
    crash = ServerProcess(["--scripted", json.dumps({**HOLD, "fault": "crash", "fault_after": 4})])
    try:
        evaluate(crash, tmp_path / "crash", EvalConfig(**FAST), progress=False)
    finally:
        crash.stop()
    # every restart serves 4 good chunks: episode 0 (3 chunks) passes, 1 dies at its 2nd chunk, 2 passes, ...
    ran_out = "horizon reached"  # a policy holding still never lifts the cube
    assert failures(tmp_path / "crash") == {0: ran_out, 1: "connection lost", 2: ran_out, 3: "connection lost"}
    assert crash.restarts == 1  # after episode 1 (episode 3 is the last)
    # a hung server ignores SIGTERM (its request thread sleeps on): each one costs stop_group's 10 s before the
    # SIGKILL, so three episodes, one hang: episode 1 times out, episode 2 runs on the server restarted after it
    hang = ServerProcess(["--scripted", json.dumps({**HOLD, "fault": "hang", "fault_after": 4})])
    t0 = time.monotonic()
    try:
        evaluate(hang, tmp_path / "hang", EvalConfig(**{**FAST, "episodes": 3}, step_timeout=1.0), progress=False)
    finally:
        hang.stop()
    assert failures(tmp_path / "hang") == {0: ran_out, 1: "timeout", 2: ran_out}
    assert hang.restarts == 1
    assert time.monotonic() - t0 < 60


@pytest.mark.parametrize("fault,reason", [("nan", "malformed actions"), ("shape", "malformed actions"),
                                          ("error", "server error")])
def test_garbage_answers_fail_their_episode(tmp_path, fault, reason):
    server = PolicyServer(ScriptedPolicy(spec(fault=fault, fault_after=4)), ServeConfig(port=0)).start()
    try:
        evaluate(server.url, tmp_path, EvalConfig(**FAST), progress=False)
    finally:
        server.shutdown()
    got = failures(tmp_path)
    assert got[0] == "horizon reached" and all(got[i] == reason for i in (1, 2, 3)), got
    rec = read_records(tmp_path)["pick_cube/panda/pick_cube_demo/100001"]
    assert "at step 8" in rec["failure"] and rec["infra_error"] is None


def test_two_workers_match_one_and_report_compare(tmp_path, capsys):
    server = PolicyServer(ScriptedPolicy(spec(rate=0.004)), ServeConfig(port=0)).start()
    try:
        one = evaluate(server.url, tmp_path / "one", EvalConfig(**{**FAST, "video": True}), progress=True)
        two = evaluate(server.url, tmp_path / "two", EvalConfig(**FAST, workers=2), progress=False)
    finally:
        server.shutdown()
    # off a terminal (here: captured), the progress of the first is plain lines, with the success count
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "eval demo: 0/4 episodes done, 4 to run" and "\r" not in "".join(lines)
    assert lines[1].startswith("eval demo: 1/4 episodes (success 0/1), ") and "episodes/min" in lines[1]
    assert lines[-1].startswith("eval demo: 4/4 episodes (success 0/4), ")
    # every episode that ran out of steps says so, with the progress it reached, in records and report
    rec = read_records(tmp_path / "one")["pick_cube/panda/pick_cube_demo/100000"]
    assert rec["failure"].startswith("horizon reached: not done after 24 steps (max_steps 24); progress ")
    assert one["tasks"]["pick_cube"]["failures"] == {"horizon reached": 4}

    def table(r):
        return [(e["seed"], e["success"], e["steps"], e["progress"]) for e in r["tasks"]["pick_cube"]["table"]]

    assert table(one) == table(two)
    html = (tmp_path / "one" / "report.html").read_text()
    assert "<svg" in html and "pick_cube" in html and html.count("<video") == 2
    assert html.count("<td>horizon reached: not done after 24 steps") == 4 and "<td></td></tr>" not in html
    video = json.loads((tmp_path / "one" / "results.json").read_text())["tasks"]["pick_cube"]["table"][0]["video"]
    from dexvla.data.video import VideoDecoder

    assert len(VideoDecoder(tmp_path / "one" / video)) == 24
    assert dostwins_main(["eval", "compare", str(tmp_path / "one"), str(tmp_path / "two")]) == 0
    printed = capsys.readouterr().out
    assert "pick_cube" in printed and "+0.0% [" in printed and "not distinguishable" in printed


def test_render_mode_reaches_the_twins_and_is_part_of_the_evaluation(tmp_path):
    from dostwins import env as twin_env

    server = PolicyServer(ScriptedPolicy(spec()), ServeConfig(port=0)).start()
    try:
        quick = {**FAST, "episodes": 1, "max_steps": 8}
        evaluate(server.url, tmp_path / "e", EvalConfig(**quick, render_mode="splat"), progress=False)
        (env,) = twin_env._CACHED.values()
        assert set(env.renderer.modes.values()) == {"splat"} and env.renderer.splat_count > 0
        meta = json.loads((tmp_path / "e" / "eval.json").read_text())
        assert meta["twin"]["render_mode"] == "splat"
        with pytest.raises(ValueError, match="another twin"):  # resuming it in mesh mode would mix renderers
            evaluate(server.url, tmp_path / "e", EvalConfig(**quick), progress=False)
        evaluate(server.url, tmp_path / "e", EvalConfig(**quick, render_mode="splat"), progress=False)  # resumes
    finally:
        server.shutdown()


def test_eval_cli_errors(tmp_path, capsys):
    assert dostwins_main(["eval", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "not a checkpoint folder" in capsys.readouterr().err
    assert dostwins_main(["eval", "http://127.0.0.1:9", "--out", str(tmp_path / "o"), "--connect-timeout", "0.5"]) == 2
    assert "no policy server answers" in capsys.readouterr().err
    assert dostwins_main(["eval", "compare", str(tmp_path)]) == 2
    assert dostwins_main(["eval", "http://x:1", "--suite", "nope", "--out", str(tmp_path / "o")]) == 2
    assert "no suite 'nope'" in capsys.readouterr().err
    server = PolicyServer(ScriptedPolicy(spec()), ServeConfig(port=0)).start()
    try:  # the folder holds another evaluation
        out = tmp_path / "same"
        evaluate(server.url, out, EvalConfig(**FAST), progress=False)
        with pytest.raises(ValueError, match="another episodes"):
            evaluate(server.url, out, EvalConfig(**{**FAST, "episodes": 2}), progress=False)
    finally:
        server.shutdown()


def test_two_rates_are_told_apart_by_the_interval_of_their_difference(tmp_path, capsys):
    """Newcombe's hybrid score interval (1998, method 10) for B - A: his worked example, then the demo's 0/20 vs
    4/20, whose 95% interval holds 0: not distinguishable."""
    from dostwins.eval.results import rate_difference, summarize, verdict, write_results

    d, lo, hi = rate_difference(48, 80, 56, 70)
    assert d == pytest.approx(0.2) and (lo, hi) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    assert rate_difference(0, 20, 4, 20)[1] < 0 < rate_difference(0, 20, 6, 20)[1]
    assert verdict({"successes": 0, "episodes": 20}, {"successes": 4, "episodes": 20}) == "not distinguishable"
    assert verdict({"successes": 0, "episodes": 20}, {"successes": 6, "episodes": 20}, ("base", "pol")) == \
        "pol is better"
    assert verdict({"successes": 9, "episodes": 10}, {"successes": 1, "episodes": 10}) == "A is better"

    def results(successes: int) -> dict:
        recs = [{"task": "pick_cube", "robot": "panda", "scene": "", "seed": i, "success": i < successes, "steps": 5,
                 "progress": {}, "failure": None if i < successes else "horizon reached: x"} for i in range(20)]
        return summarize(recs)

    for name, k in (("mean_action", 0), ("policy", 4)):
        (tmp_path / name).mkdir()
        write_results(tmp_path / name, results(k))
    assert dostwins_main(["eval", "compare", str(tmp_path / "mean_action"), str(tmp_path / "policy")]) == 0
    rows = capsys.readouterr().out.splitlines()
    overall = next(r for r in rows if r.startswith("overall"))
    assert "+20.0% [-0.1%,+41.6%]" in overall and overall.endswith("not distinguishable")
    assert not any("apart" in r or "policy is better" in r for r in rows)  # (the demo's: tests/examples)


def test_records_from_before_the_horizon_reason_get_it_when_read(tmp_path):
    old = {"key": "pick_cube/panda//7", "task": "pick_cube", "robot": "panda", "scene": "", "seed": 7,
           "success": False, "steps": 60, "progress": {"lifted": 0.0}, "failure": None, "video": None}
    (tmp_path / "episodes.jsonl").write_text(json.dumps(old) + "\n" + json.dumps({**old, "key": "b", "success": True})
                                             + "\n")
    recs = read_records(tmp_path)
    assert recs["pick_cube/panda//7"]["failure"] == "horizon reached: not done after 60 steps; progress lifted 0.00"
    assert recs["b"]["failure"] is None


def test_non_absolute_chunks_run_on_the_controllers_absolute_form():
    from dexvla.policies.types import PolicyInfo
    from dostwins.eval.runner import twin_setup
    from dostwins.robots.controllers import CONTROLLERS

    assert {n: c.absolute_form for n, c in CONTROLLERS.items()} == {"joint": "joint", "ee_delta": "ee_abs",
                                                                   "ee_abs": "ee_abs"}
    assert all(CONTROLLERS[c.absolute_form].meaning == "absolute" for c in CONTROLLERS.values())
    info = PolicyInfo(policy="p", model="m", action_dim=7, state_dim=7, horizon=4, meaning="delta", gripper_dims=[6],
                      cameras=["front", "wrist"], image_size=[32, 32], controller="ee_delta",
                      camera_sizes={"front": [30, 40]})
    setup = twin_setup(info)
    assert setup.controller == "ee_abs" and setup.size == ImageSize(height=30, width=40)
    assert setup.to_json()["size"] == [40, 30]  # eval.json keeps [width, height]
    with pytest.raises(KeyError, match="no controller 'ee_vel'"):
        twin_setup(info, controller="ee_vel")


def test_a_finished_evaluation_resumed_starts_no_server(tmp_path):
    quick = EvalConfig(episodes=1, max_steps=8, video=False)
    first = ServerProcess(["--scripted", json.dumps(HOLD)])
    try:
        done = evaluate(first, tmp_path, quick, progress=False)
    finally:
        first.stop()
    assert first.restarts == 0  # it was started once
    again = ServerProcess(["--scripted", json.dumps(HOLD)])
    t0 = time.monotonic()
    try:
        resumed = evaluate(again, tmp_path, quick, progress=False)
    finally:
        again.stop()
    assert again.restarts == -1 and again.proc is None  # never started: nothing was left to run
    assert resumed["overall"] == done["overall"] and time.monotonic() - t0 < 10
    with pytest.raises(ValueError, match="another twin"):  # and the folder's evaluation is still checked
        evaluate(again, tmp_path, EvalConfig(episodes=1, max_steps=8, video=False, controller="joint"),
                 progress=False)
    assert again.proc is None


def test_a_failed_evaluation_leaves_no_folder_it_made_and_empty(tmp_path, capsys):
    out = tmp_path / "new" / "eval"
    argv = ["eval", "http://127.0.0.1:9", "--connect-timeout", "0.3", "--no-video", "--out"]
    assert dostwins_main([*argv, str(out)]) == 2
    assert "no policy server answers" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # both folders it made are gone
    before = tmp_path / "before"
    (before / "kept").mkdir(parents=True)
    assert dostwins_main([*argv, str(before / "kept")]) == 2
    assert (before / "kept").is_dir()  # there before: never removed, even empty
    assert dostwins_main(["eval", str(tmp_path / "not_a_checkpoint"), "--out", str(tmp_path / "o2")]) == 2
    assert "not a checkpoint folder" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_real_time_chunking_with_a_policy_that_does_not_inpaint_is_refused_up_front(tmp_path):
    server = PolicyServer(ScriptedPolicy(spec()), ServeConfig(port=0)).start()
    try:
        with pytest.raises(ValueError, match=r"scheme rtc: the policy \(scripted\) does not do real-time chunking"):
            evaluate(server.url, tmp_path / "e", EvalConfig(**FAST, scheme="rtc"), progress=False)
    finally:
        server.shutdown()
    assert not (tmp_path / "e").exists()
