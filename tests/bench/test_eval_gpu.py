"""bench/eval_gpu.py (issue 16's evaluation episodes/hour): its refusals of bad counts, and (slow) its whole path at
--tiny size on the CPU: real collection, a checkpoint by the real trainer, and the three ``dostwins eval`` ways (the
CPU evaluator, the mjwarp batch served and in process) on Warp's CPU device, every episode scored, the JSON written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "eval_gpu.py"


def _run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(("args", "named"), [(["--worlds", "0"], "--worlds"), (["--workers", "0"], "--workers"),
                                             (["--steps", "-1"], "--steps")])
def test_bad_counts_are_refused_before_any_work(tmp_path, args, named):
    res = _run(*args, "--out", str(tmp_path / "r.json"), timeout=60)
    assert res.returncode == 2 and named in res.stderr.splitlines()[-1]
    assert not (tmp_path / "r.json").exists()


@pytest.mark.slow
def test_the_three_ways_score_every_episode_at_tiny_size(tmp_path):
    out = tmp_path / "r.json"
    res = _run("--tiny", "--device", "cpu", "--sim-device", "cpu", "--worlds", "2", "--workers", "2", "--demos", "2",
               "--steps", "2", "--max-steps", "8", "--cpu-episodes", "4", "--out", str(out))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert [(r["way"], r["at_once"], r["episodes"]) for r in doc["runs"]] == [
        ("cpu", 2, 4), ("served", 2, 4), ("in_process", 2, 4)]
    for r in doc["runs"]:
        assert r["not_run"] == 0 and r["steps_per_episode"] == 8
        assert r["steady_episodes_per_hour"] > 0 and r["ratio_vs_cpu"] > 0
        assert "--backend" in r["command"] if r["way"] != "cpu" else "--workers" in r["command"]
    assert doc["runs"][0]["ratio_vs_cpu"] == pytest.approx(1.0)
