"""``dostwins eval --servers N`` / ``--gpus N``: a submission served by several real ``dexvla serve`` children (a
scripted policy, the tiny checkpoint on the CPU), the twin workers' episodes spread over them. Against one server: the
same per-episode records (deterministic policies: same seeds, same steps, successes and progress), every server
served episodes (the records' server, gpu and url), resume, a dead server restarted; several checkpoints in one
command, each into its own folder; and the refusals (``--gpus`` on this GPU-less machine included)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import psutil
import pytest

from dostwins.cli import main as dostwins_main
from dostwins.eval import EvalConfig, ServerProcess, evaluate, for_checkpoint
from dostwins.eval.results import read_records
from dostwins.eval.submission import ServerPool, checkpoint_args, checkpoint_identity, serve_pool

from ...checkpoints import copy_checkpoint, flip_last_byte
from .test_in_process import twin_checkpoint  # noqa: F401 - the fixture: the tiny checkpoint with the twin's views

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HOLD = {"state_dim": 7, "horizon": 8, "rate": 0.004, "gripper_dims": [6], "gripper": 1.0,
        "cameras": ["front", "wrist"], "camera_size": [32, 32], "controller": "ee_abs"}
SCRIPTED = ["--scripted", json.dumps(HOLD)]
FAST = {"episodes": 4, "max_steps": 24, "video": False}  # 3 chunks per episode
PER_RUN = ("policy_ms", "env_ms", "wall_s", "url", "server", "gpu")  # timings, and which server ran it


def scored(out: Path) -> dict[str, dict]:
    """The records of ``out`` without what differs from run to run."""
    return {k: {f: v for f, v in r.items() if f not in PER_RUN} for k, r in read_records(out).items()}


def test_two_servers_give_the_one_servers_records_and_resume(tmp_path):
    """4 episodes, 2 scripted servers pinned to GPU ids 7 and 9 (the scripted policy needs none, so the pinning is
    seen in the children's environment), 2 workers: the one server's records; each server ran episodes; a resume
    runs only what is missing, on a new pool."""
    with ServerProcess(SCRIPTED) as one:
        evaluate(one, tmp_path / "one", EvalConfig(**FAST), progress=False)
    pool = serve_pool(SCRIPTED, 2, gpus=["7", "9"], log_dir=tmp_path)
    try:
        evaluate(pool, tmp_path / "two", EvalConfig(**FAST, workers=2), progress=False)
        pinned = [psutil.Process(s.proc.pid).environ().get("CUDA_VISIBLE_DEVICES") for s in pool.servers]
        urls = [s.url for s in pool.servers]
    finally:
        pool.stop()
    assert pinned == ["7", "9"]
    assert scored(tmp_path / "two") == scored(tmp_path / "one") and len(scored(tmp_path / "one")) == 4
    recs = read_records(tmp_path / "two").values()
    assert sorted({(r["server"], r["gpu"], r["url"]) for r in recs}) == [(0, "7", urls[0]), (1, "9", urls[1])]
    assert [p.name for p in sorted(tmp_path.glob("server-*.log"))] == ["server-0.log", "server-1.log"]
    meta = {k: json.loads((tmp_path / d / "eval.json").read_text()) for k, d in (("one", "one"), ("two", "two"))}
    assert meta["two"]["submission"] == meta["one"]["submission"] == " ".join(SCRIPTED)

    lines = (tmp_path / "two" / "episodes.jsonl").read_text().splitlines()
    (tmp_path / "two" / "episodes.jsonl").write_text("\n".join(lines[:2]) + "\n")
    with serve_pool(SCRIPTED, 2) as again:
        evaluate(again, tmp_path / "two", EvalConfig(**FAST, workers=2), progress=False)
    assert scored(tmp_path / "two") == scored(tmp_path / "one")
    assert len((tmp_path / "two" / "episodes.jsonl").read_text().splitlines()) == 4  # 2 kept, 2 run again
    with ServerProcess(SCRIPTED) as one:  # the pool's evaluation is the one server's: it resumes there too
        evaluate(one, tmp_path / "two", EvalConfig(**FAST), progress=False)


def test_a_server_of_the_pool_that_dies_is_restarted_for_its_next_episode(tmp_path):
    """Each server serves 4 good chunks, then dies: with 2 servers kept busy by 2 workers each one's first episode (3
    chunks) passes, its second dies at its 2nd chunk (the policy's crash: ``connection lost``), its third runs on it
    restarted (another URL)."""
    crash = ["--scripted", json.dumps({**HOLD, "fault": "crash", "fault_after": 4})]
    pool = serve_pool(crash, 2)
    try:
        evaluate(pool, tmp_path, EvalConfig(**{**FAST, "episodes": 6}, workers=2), progress=False)
    finally:
        pool.stop()
    recs = list(read_records(tmp_path).values())
    kinds = sorted((r["failure"] or "").split(":")[0] for r in recs)
    assert kinds == ["connection lost"] * 2 + ["horizon reached"] * 4 and all(r["infra_error"] is None for r in recs)
    assert [s.restarts for s in pool.servers] == [1, 1] and pool.restarts == 2
    for server in (0, 1):
        assert len({r["url"] for r in recs if r["server"] == server}) == 2  # before and after its restart


def test_a_server_released_broken_is_stopped_and_its_next_episode_restarts_it():
    """What the evaluation does with a server that hung or died in an episode (below, end to end): stopped at once (a
    hung one still answers its health check, so ensure alone would keep it), started again for the next episode
    given it; a stale record (of the URL before the restart) stops nothing."""
    with serve_pool(SCRIPTED, 1) as pool:
        i, url = pool.pick()
        assert (i, url, pool.load) == (0, pool.servers[0].url, [1])
        pool.release(0, url, broken=True)
        assert not pool.servers[0].alive() and pool.load == [0]
        again = pool.pick()[1]
        assert again != url and pool.restarts == 1
        pool.release(0, url, broken=True)  # another episode of the old server, recorded after the restart
        assert pool.servers[0].alive() and pool.servers[0].url == again


@pytest.mark.slow
def test_a_hung_server_of_the_pool_is_restarted_for_its_next_episode(tmp_path):
    """A pool of one (``--gpus 1``) whose server hangs after 4 chunks: episode 1 times out, and the server, which still
    answers its health check, is stopped (stop_group's 10 s: it ignores SIGTERM) so that episode 2 runs on a fresh
    one, as the one-server path does."""
    hang = serve_pool(["--scripted", json.dumps({**HOLD, "fault": "hang", "fault_after": 4})], 1, gpus=["0"])
    try:
        evaluate(hang, tmp_path, EvalConfig(**{**FAST, "episodes": 3}, step_timeout=1.0), progress=False)
    finally:
        hang.stop()
    recs = sorted(read_records(tmp_path).values(), key=lambda r: r["seed"])
    assert [(r["failure"] or "").split(":")[0] for r in recs] == ["horizon reached", "timeout", "horizon reached"]
    assert hang.restarts == 1 and recs[0]["url"] == recs[1]["url"] != recs[2]["url"]
    assert {(r["server"], r["gpu"]) for r in recs} == {(0, "0")}


def test_a_pool_is_refused_where_its_servers_would_not_all_be_busy_or_used(tmp_path):
    pool = serve_pool(SCRIPTED, 2)  # never started: refused before
    for cfg, said in ((EvalConfig(**FAST), "^workers 1 keeps 1 of the 2 policy servers busy: give at least 2"),
                      (EvalConfig(**FAST, worlds=2), "twin worker processes \\(workers\\) over the servers; worlds 2 "
                                                     "on backend mujoco is a batch of twins in one process"),
                      (EvalConfig(**FAST, ray=""), "^ray puts a policy server on every GPU of the cluster itself: drop "
                                                   "the pool of 2 policy servers$")):
        with pytest.raises(ValueError, match=said):
            evaluate(pool, tmp_path / "e", cfg, progress=False)
    assert all(s.proc is None for s in pool.servers) and not (tmp_path / "e").exists()
    with pytest.raises(ValueError, match="was given 1 GPUs"):
        ServerPool([ServerProcess(SCRIPTED)] * 2, ["0"])


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_the_flags_that_cannot_go_with_several_servers_are_one_line(tmp_path, capsys):
    out = tmp_path / "e"
    base = ["eval", "--scripted", json.dumps(HOLD), "--episodes", "1", "--out", str(out)]
    ck = str(tmp_path / "ck")
    cases = [([*base, "--gpus", "2"], "error: --gpus 2: this machine has 0 GPUs, not 2 (torch.cuda.device_count())"),
             ([*base, "--servers", "2", "--in-process"], "--in-process runs the policy in this process, not in policy "
                                                         "servers: drop --servers 2"),
             ([*base, "--gpus", "2", "--ray"], "--ray puts a policy server on every GPU of the cluster itself: drop "
                                               "--gpus 2"),
             ([*base, "--servers", "2", "--worlds", "4"], "--servers 2 spreads the episodes of twin worker processes "
                                                          "(--workers) over the servers; --worlds 4 on --backend "
                                                          "mujoco is a batch of twins in one process: drop one"),
             ([*base, "--gpus", "1", "--backend", "mjwarp"], "--backend mjwarp is a batch of twins"),
             ([*base, "--servers", "2", "--workers", "1"], "--workers 1 keeps 1 of the 2 policy servers busy: give at "
                                                           "least 2 (default: 2)"),
             ([*base, "--gpus", "2", "--servers", "2"], "drop --servers 2"),
             ([*base, "--servers", "0"], "--servers 0: the number of policy servers is at least 1"),
             (["eval", ck, "--gpus", "1", "--device", "cpu", "--out", str(out)], "--device cpu (use auto or cuda)"),
             (["eval", "http://127.0.0.1:9", "--servers", "2", "--out", str(out)], "--servers 2 starts policy servers "
                                                                                   "of a checkpoint folder"),
             (["eval", ck, "http://127.0.0.1:9", "--out", str(out)], "http://127.0.0.1:9 is a policy server"),
             (["eval", ck, str(tmp_path / "nope"), "--out", str(out)], "not a checkpoint folder (no exp.json)")]
    for argv, said in cases:
        assert dostwins_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1 and err.startswith("error: "), (argv, err)
    assert not out.exists()


def test_several_checkpoints_each_get_their_own_results_and_resume_on_two_servers(twin_checkpoint,  # noqa: F811
                                                                                   tmp_path, capsys, caplog):
    """Three checkpoints in one command (the tiny one under two names, a damaged copy between them), one server each:
    each into OUT/<its name>, the damaged one refused in one line and the next one run. Then the command again on 2
    CPU servers, ck_b's records gone: ck_a (finished) starts no server, ck_b's 2 episodes run one on each server, with
    the records one server gave."""
    a = copy_checkpoint(twin_checkpoint, tmp_path / "runs" / "ck_a")
    b = copy_checkpoint(twin_checkpoint, tmp_path / "runs" / "ck_b")
    bad = copy_checkpoint(twin_checkpoint, tmp_path / "runs" / "ck_bad")
    flip_last_byte(bad / "model.safetensors")  # same size: only the sha256 tells
    out = tmp_path / "several"
    quick = ["--episodes", "2", "--max-steps", "8", "--no-video", "--device", "cpu", "--out", str(out)]
    assert dostwins_main(["eval", str(a), str(bad), str(b), *quick]) == 2
    printed = capsys.readouterr()
    err = [ln for ln in printed.err.splitlines() if ln.startswith("error: ")]
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: ") and "model.safetensors: sha256 " in err[0], err
    assert f"wrote {out / 'ck_a' / 'results.json'}" in printed.out and f"wrote {out / 'ck_b'}" in printed.out
    one = scored(out / "ck_a")
    assert scored(out / "ck_b") == one and len(one) == 2
    for ck in (a, b):
        assert json.loads((out / ck.name / "eval.json").read_text())["submission"] == str(ck.resolve())
        assert json.loads((out / ck.name / "results.json").read_text())["overall"]["episodes"] == 2
    assert not (out / "ck_bad" / "eval.json").exists()

    before = (out / "ck_a" / "episodes.jsonl").read_text()
    (out / "ck_b" / "episodes.jsonl").unlink()
    with caplog.at_level(logging.INFO, logger="dostwins.eval"):
        assert dostwins_main(["eval", str(a), str(b), *quick, "--servers", "2"]) == 0
    assert sum("policy server started" in r.getMessage() for r in caplog.records) == 2  # ck_b's two; ck_a: none
    assert (out / "ck_a" / "episodes.jsonl").read_text() == before
    assert scored(out / "ck_b") == one
    assert sorted(r["server"] for r in read_records(out / "ck_b").values()) == [0, 1]
    assert sorted(p.name for p in (out / "ck_b").glob("server-*.log")) == ["server-0.log", "server-1.log"]
    assert dostwins_main(["eval", str(a), str(tmp_path / "runs" / ".." / "runs" / "ck_a"), *quick]) == 2
    assert "another checkpoint of the command has its folder name, 'ck_a'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_checkpoint_on_two_cpu_servers_gives_the_one_servers_records(twin_checkpoint, tmp_path):  # noqa: F811
    """The tiny checkpoint (deterministic) served twice on the CPU, 2 workers, 4 episodes: the records of one server
    of it, the same submission in eval.json; both servers served."""
    quick = {"episodes": 4, "max_steps": 8, "video": False}
    with for_checkpoint(twin_checkpoint, device="cpu") as one:
        evaluate(one, tmp_path / "one", EvalConfig(**quick), progress=False)
    with serve_pool(checkpoint_args(twin_checkpoint, device="cpu"), 2, identity=checkpoint_identity(twin_checkpoint),
                    log_dir=tmp_path) as pool:
        evaluate(pool, tmp_path / "two", EvalConfig(**quick, workers=2), progress=False)
    assert scored(tmp_path / "two") == scored(tmp_path / "one") and len(scored(tmp_path / "one")) == 4
    assert {r["server"] for r in read_records(tmp_path / "two").values()} == {0, 1}
    meta = [json.loads((tmp_path / d / "eval.json").read_text()) for d in ("one", "two")]
    assert meta[0]["submission"] == meta[1]["submission"] == str(twin_checkpoint.resolve())
