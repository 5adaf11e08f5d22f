"""The evaluator when things around it fail: killed with SIGKILL (its policy server child must die too), a
results log torn by a kill (resumable any number of times), a policy server at a URL that dies mid-evaluation
(infrastructure, not the policy's failure: left unscored, exit status 4, run on --resume). Real twins, real
`dexvla serve` processes, real signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest

from dexvla.serve.client import PolicyClient
from dexvla.serve.scripted import ScriptedPolicy
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.cli import EXIT_NOT_RUN
from dostwins.cli import main as dostwins_main
from dostwins.eval import EvalConfig, ServerProcess, evaluate, wilson
from dostwins.eval.results import EPISODES_FILE, read_records, reason_kind

from .helpers import wait_for
from .test_eval import FAST, HOLD, free_port, serve_process, spec

QUICK = ["--suite", "demo", "--max-steps", "24", "--no-video"]  # 3 chunks of 8 per episode, as FAST


def gone(p: psutil.Process) -> bool:
    try:
        return p.status() == psutil.STATUS_ZOMBIE  # dead, not yet reaped by its new parent
    except psutil.NoSuchProcess:
        return True


def listening_server(evaluator: psutil.Process) -> psutil.Process | None:
    for child in evaluator.children():
        try:
            if "serve" in child.cmdline() and any(c.status == psutil.CONN_LISTEN for c in child.net_connections("tcp")):
                return child
        except psutil.NoSuchProcess:
            pass
    return None


# ---------------------------------------------------------------------------------------------- 1: SIGKILL
def test_sigkilled_evaluator_takes_its_policy_server_with_it(tmp_path):
    slow = json.dumps({**HOLD, "latency_s": 1.0})  # the evaluator is mid-episode for seconds
    ev = subprocess.Popen([sys.executable, "-m", "dostwins", "eval", "--scripted", slow, *QUICK, "--episodes", "1",
                           "--out", str(tmp_path / "ev")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    server = None
    try:
        server = wait_for(lambda: listening_server(psutil.Process(ev.pid)), 30, "no policy server child listening")
        own_group = os.getpgid(server.pid) == server.pid != os.getpgid(ev.pid)
        ev.send_signal(signal.SIGKILL)
        ev.wait(10)
        wait_for(lambda: gone(server), 3, f"the policy server (pid {server.pid}) outlived its killed evaluator")
        assert own_group, "the policy server runs in the evaluator's process group"
    finally:
        ev.kill()
        ev.wait()
        if server is not None and not gone(server):
            server.kill()


def test_sigkilled_evaluator_takes_its_twin_workers_with_it(tmp_path):
    """With --workers 2 every process the evaluator started (server, twin workers, resource tracker) ends with it."""
    slow = json.dumps({**HOLD, "latency_s": 1.0})
    ev = subprocess.Popen([sys.executable, "-m", "dostwins", "eval", "--scripted", slow, *QUICK, "--episodes", "4",
                           "--workers", "2", "--out", str(tmp_path / "ev")], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    family: list[psutil.Process] = []
    try:
        parent = psutil.Process(ev.pid)
        wait_for(lambda: listening_server(parent) and len(parent.children()) >= 3, 60,
                 "no server and two twin workers")
        family = parent.children(recursive=True)
        ev.send_signal(signal.SIGKILL)
        ev.wait(10)
        wait_for(lambda: all(gone(p) for p in family), 10,
                 f"{[p.pid for p in family if not gone(p)]} outlived the killed evaluator")
    finally:
        ev.kill()
        ev.wait()
        for p in family:
            if not gone(p):
                p.kill()


def test_a_server_started_from_a_short_lived_thread_outlives_the_thread():
    """The parent-death signal fires when the forking *thread* exits: the fork must not happen on the caller's."""
    server = ServerProcess(["--scripted", json.dumps(HOLD)], start_timeout=30)
    try:
        t = threading.Thread(target=server.start)
        t.start()
        t.join()
        time.sleep(0.5)
        assert server.alive() and PolicyClient(server.url, timeout=5).health()
    finally:
        server.stop()


# ---------------------------------------------------------------------------------------------- 2: a torn log
def test_a_torn_last_record_survives_any_number_of_resumes(tmp_path):
    out = tmp_path / "ev"
    cfg = EvalConfig(**{**FAST, "episodes": 3, "max_steps": 8})
    server = PolicyServer(ScriptedPolicy(spec()), ServeConfig(port=0)).start()
    try:
        evaluate(server.url, out, cfg, progress=False)
        log = out / EPISODES_FILE
        text = log.read_text()
        last = text.splitlines()[-1]
        log.write_text(text[: len(text) - len(last) // 2 - 1])  # a kill halfway through the last append
        assert len(read_records(out)) == 2
        for _ in range(2):  # the first resume runs the torn episode again, the second nothing
            results = evaluate(server.url, out, cfg, progress=False)
            assert results["overall"]["episodes"] == 3 and len(read_records(out)) == 3
        lines = log.read_text().splitlines()
        assert len(lines) == 3 and all(json.loads(line)["key"] for line in lines)
    finally:
        server.shutdown()
    with open(log, "a") as f:  # a complete line that is not JSON is no torn append: an error naming it
        f.write("{not json\n")
    with pytest.raises(ValueError, match=r"episodes\.jsonl:4: not a JSON line"):
        read_records(out)


# ---------------------------------------------------------------------------------------------- 3: server gone
def test_a_url_server_that_dies_leaves_episodes_unscored_until_resumed(tmp_path, capsys):
    """The server at the URL crashes at episode 1's second chunk: episode 0 is scored, 1 (connection lost), 2
    (unreachable) and 3 (not attempted) are not; exit status 4 with one line saying so. A server back on the same
    port and --resume: 1-3 run, 0 does not run again, exit 0."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    argv = ["eval", url, *QUICK, "--episodes", "4", "--connect-timeout", "1", "--out", str(tmp_path / "ev")]
    proc = serve_process(port, fault="crash", fault_after=4)  # dies on its 5th chunk: episode 1, step 8
    try:
        assert dostwins_main(argv) == EXIT_NOT_RUN
    finally:
        proc.kill()
        proc.wait()
    printed = capsys.readouterr()
    assert printed.err.strip().splitlines()[-1] == (f"3 episodes not run: the policy server at {url} was "
                                                    f"unreachable; rerun with --resume")
    recs = sorted(read_records(tmp_path / "ev").values(), key=lambda r: r["seed"])
    # nothing is held against the policy but its own doing: episode 0 ran out of steps
    assert [reason_kind(r["failure"]) for r in recs] == ["horizon reached", "", "", ""]
    why = [(r["infra_error"] or "").split(":")[0] for r in recs]
    assert why == ["", "connection lost", "unreachable", "unreachable"]
    assert "at step 8" in recs[1]["infra_error"] and "not attempted" in recs[3]["infra_error"]
    results = json.loads((tmp_path / "ev" / "results.json").read_text())
    task = results["tasks"]["pick_cube"]
    assert (task["episodes"], task["successes"], task["failures"]) == (1, 0, {"horizon reached": 1})
    assert [r["seed"] for r in task["table"]] == [100_000]
    assert task["not_run"]["episodes"] == 3 and task["not_run"]["reasons"] == {"connection lost": 1, "unreachable": 2}
    assert results["overall"]["ci95"] == list(wilson(0, 1))  # of the one episode scored, not of 0/4
    row = next(line for line in printed.out.splitlines() if line.startswith("pick_cube"))
    assert row.split()[-2:] == ["1", "3"]  # episodes scored, not run
    html = (tmp_path / "ev" / "report.html").read_text()
    assert "3 episodes not run" in html and "episodes not run</summary>" in html

    proc = serve_process(port)
    try:
        assert dostwins_main([*argv, "--resume"]) == 0
    finally:
        proc.kill()
        proc.wait()
    lines = (tmp_path / "ev" / EPISODES_FILE).read_text().splitlines()
    assert len(lines) == 7 and sorted(json.loads(x)["seed"] for x in lines[4:]) == [100_001, 100_002, 100_003]
    results = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert results["overall"]["episodes"] == 4 and results["overall"]["not_run"]["episodes"] == 0
    assert all(reason_kind(r["failure"]) == "horizon reached" and r["infra_error"] is None and r["steps"] == 24
               for r in read_records(tmp_path / "ev").values())


def test_resume_needs_an_evaluation_to_resume(tmp_path, capsys):
    assert dostwins_main(["eval", "http://127.0.0.1:9", "--resume", "--out", str(tmp_path / "none")]) == 2
    assert "no evaluation to resume" in capsys.readouterr().err


def test_a_server_that_cannot_start_is_one_line_not_a_bug(tmp_path, capsys):
    """A submission whose server does not come up is refused with why (exit 2), not reported as an evaluator bug."""
    from dostwins.eval.submission import ServerStartError

    with pytest.raises(ServerStartError, match=r"did not start .*invalid int value: 'x'.*server\.log"):
        ServerProcess(["--scripted", json.dumps(HOLD), "--port", "x"], start_timeout=60,
                      log_path=tmp_path / "server.log").start()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_a_checkpoint_served_on_a_missing_gpu_is_one_line(tiny_checkpoint, tmp_path, capsys):
    code = dostwins_main(["eval", str(tiny_checkpoint), "--device", "cuda", *QUICK, "--episodes", "1", "--out",
                          str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and "CUDA is not available" in err and "a bug" not in err, err
