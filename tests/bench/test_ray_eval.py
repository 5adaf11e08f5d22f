"""bench/ray_eval.py's arithmetic: the steady rate after the start-up's k records, and the derived figures when a
run has no more episodes than workers (no steady rate: those figures null with a note, the others still there)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "ray_eval.py"


def _load():
    spec = importlib.util.spec_from_file_location("ray_eval", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _run(times: list[float], k: int, mod) -> dict:
    return {"episodes": len(times), "episodes_per_hour": len(times) / (times[-1] + 1) * 3600,
            "first_record_s": times[0], "steady_episodes_per_hour": mod.steady_rate(times, k),
            "mean_episode_wall_s": 0.5}


def test_steady_rate_and_the_figures_of_runs_without_one():
    mod = _load()
    assert mod.steady_rate([1.0, 2.0, 4.0, 6.0], 2) == pytest.approx(2 / 4.0 * 3600)  # records 3, 4 over 2 s..6 s
    assert mod.steady_rate([1.0, 2.0], 2) is None and mod.steady_rate([1.0], 1) is None
    assert mod.steady_rate([1.0, 2.0], 1) == pytest.approx(3600)
    two = [3.0, 3.5]  # 2 episodes: none after the 2 workers' start-up
    runs = {"workers 2": _run(two, 2, mod), "ray 2": _run([9.0, 9.4], 2, mod), "ray 1": _run([8.0, 9.0], 1, mod),
            "workers 1": _run([2.0, 3.0], 1, mod)}
    d = mod.derive(runs)
    assert d["ray2_vs_workers2_steady"] is None and d["ray2_vs_ray1_steady"] is None
    assert "workers 2, ray 2" in d["notes"]
    assert d["ray2_vs_workers2_wall"] == pytest.approx(runs["ray 2"]["episodes_per_hour"] /
                                                       runs["workers 2"]["episodes_per_hour"])
    assert d["overhead_per_episode_s"] == pytest.approx(0.0) and d["startup_overhead_s"] == pytest.approx(6.0)
    assert d["gap_per_episode_s"] == pytest.approx({"ray 1": 0.5, "workers 1": 0.5})
    assert mod._fmt(None, ".2f", unit="x") == "n/a" and mod._fmt(0.5, "+.0f", 1000, " ms") == "+500 ms"
    runs["workers 2"] = runs["ray 2"] = _run([1.0, 2.0, 3.0], 2, mod)
    assert "notes" not in mod.derive(runs)
