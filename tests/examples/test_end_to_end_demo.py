"""The README's main command, end to end (slow: about 10 minutes on 2 cores): collect, train, serve, evaluate
within 30 minutes; the trained policy must succeed in at least half the episodes and more often than the mean-action
baseline, and the demo reports whether 20 episodes can tell the two apart. And (fast) the demo's verdict
is the one `dostwins eval compare` prints for the same two evaluations."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from dostwins.cli import main as dostwins_main
from dostwins.eval.results import summarize, write_results

DEMO = Path(__file__).resolve().parents[2] / "examples" / "end_to_end_demo.py"


def _results(successes: int, n: int = 20) -> dict:
    """The results of ``n`` real-looking pick_cube episodes, ``successes`` of them successes."""
    return summarize([{"task": "pick_cube", "robot": "panda", "scene": "pick_cube_demo", "seed": 100_000 + i,
                       "success": i < successes, "steps": 30 if i < successes else 60, "progress": {"lifted": 0.0},
                       "failure": None if i < successes else "horizon reached: not done after 60 steps"}
                      for i in range(n)])


def test_the_demo_says_what_eval_compare_says(tmp_path, capsys):
    """4/20 against the baseline's 0/20 (what the demo got): the 95% interval of the difference holds 0, so
    neither `eval compare` nor the demo's summary may say the policy beats the baseline (it used to)."""
    spec = importlib.util.spec_from_file_location("end_to_end_demo", DEMO)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    for base_k, pol_k, said in ((0, 4, "not distinguishable"), (0, 9, "policy is better")):
        for name, k in zip(demo.NAMES, (base_k, pol_k)):
            (tmp_path / name).mkdir(exist_ok=True)
            write_results(tmp_path / name, _results(k))
        assert dostwins_main(["eval", "compare", *(str(tmp_path / n) for n in demo.NAMES)]) == 0
        overall = next(r for r in capsys.readouterr().out.splitlines() if r.startswith("overall"))
        assert overall.endswith(said)
        assert demo.conclusion(_results(pol_k)["overall"], _results(base_k)["overall"]) == {
            "verdict": said, "beats_baseline": said == "policy is better"}


@pytest.mark.slow
def test_demo_runs_end_to_end_and_reports_its_verdict(tmp_path):
    subprocess.run([sys.executable, str(DEMO), "--out", str(tmp_path / "demo")], check=True, timeout=1800)
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["policy"]["successes"] > summary["mean_action"]["successes"], summary
    assert summary["policy"]["successes"] >= 10, summary  # issue 18's CPU goal: >= 50% (measured: 17/20 and 19/20)
    assert summary["verdict"] in ("policy is better", "not distinguishable"), summary
    assert summary["beats_baseline"] == (summary["verdict"] == "policy is better")
    assert summary["policy"]["episodes"] == summary["mean_action"]["episodes"] == 20
    assert (tmp_path / "demo" / "eval" / "policy" / "report.html").exists()
