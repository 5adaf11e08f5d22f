"""Evaluation on Ray (issue #17): episodes/hour of ``dostwins eval`` with 1 and 2 local Ray workers (``--ray
--ray-cpus N``) against today's ``--workers 2`` process pool, in one run, and Ray's overhead per episode.

    python bench/ray_eval.py [--episodes 16] [--out bench/results_ray_eval.json]

Each configuration is the command itself (``python -m dostwins.cli eval URL --suite demo ...``, a process of its
own, Ray's local instance started and stopped by it) against one scripted policy server in this process that
answers at once, so the figures are the evaluator's: 80-step pick-cube episodes, two 96x96 views, videos on (as
``bench/eval_throughput.py``). This process watches ``episodes.jsonl`` grow (every 20 ms) and reports per run:

- the command's wall time and its episodes/hour over it (start-up included: Ray's instance, worker processes);
- the seconds to the first record, and the steady episodes/hour after the start-up: the records after the first
  k (k episodes at a time) over the time from the k-th record to the last (k workers' records come in waves);
- Ray's overhead per episode, two ways: the steady seconds per episode with one Ray worker less those of
  ``--workers 1`` (one process, no fan-out; on a shared machine this moves with the load), and per run the gap
  between records not spent in an episode (the steady seconds per episode less the episodes' own mean ``wall_s``:
  dispatch, the result's way back, the record; 1 worker runs only); and Ray's start-up overhead: the first record's
  delay less ``--workers 1``'s.

On one machine Ray's workers and the pool's processes share the same cores, so the ratio against ``--workers 2``
is expected near 1: Ray buys nodes, not speed on one box.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from record_watch import run_watched, steady_rate

SPEC = ScriptedSpec(state_dim=7, horizon=8, rate=0.0, gripper_dims=[6], cameras=["front", "wrist"],
                    camera_size=[96, 96], controller="ee_abs")
RUNS = {"workers 2": ["--workers", "2"], "ray 2": ["--ray", "--ray-cpus", "2"],
        "ray 1": ["--ray", "--ray-cpus", "1"], "workers 1": ["--workers", "1"]}


def run(url: str, flags: list[str], episodes: int) -> dict:
    """One ``dostwins eval`` run: its wall time and the time (from its start) of every record."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        cmd = [sys.executable, "-m", "dostwins.cli", "eval", url, "--suite", "demo", "--episodes", str(episodes),
               "--out", str(out), *flags]
        wall, by_folder, records = run_watched(cmd, out)
        times, recs = by_folder.get(out.name, []), records.get(out.name, [])
    n, k = len(recs), int(flags[-1])  # k episodes run at a time: the first k records end the start-up
    r = {"flags": flags, "episodes": n, "wall_s": wall, "episodes_per_hour": n / wall * 3600,
         "first_record_s": times[0] if times else None, "record_times_s": times,
         "steady_episodes_per_hour": steady_rate(times, k),
         "mean_episode_wall_s": sum(rec["wall_s"] for rec in recs) / n if n else None,
         "infra_retries": sum(rec.get("infra_retries", 0) for rec in recs),
         "not_run": sum(bool(rec["infra_error"]) for rec in recs)}
    if r["steady_episodes_per_hour"] is None:
        r["note"] = f"no steady rate: {n} records, none after the first {k} (the start-up); give --episodes > {k}"
    return r


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a / b


def _less(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _per_episode_s(rate: float | None) -> float | None:
    return None if rate is None else 3600 / rate


def derive(results: dict[str, dict]) -> dict:
    """The comparisons of the runs (``RUNS``' names); a figure that needs a steady rate a run lacks is None, and
    ``notes`` says which."""
    w1, w2, r1, r2 = (results[k] for k in ("workers 1", "workers 2", "ray 1", "ray 2"))
    steady = {k: v["steady_episodes_per_hour"] for k, v in results.items()}
    derived = {
        "ray2_vs_workers2_wall": _ratio(r2["episodes_per_hour"], w2["episodes_per_hour"]),
        "ray2_vs_workers2_steady": _ratio(steady["ray 2"], steady["workers 2"]),
        "ray2_vs_ray1_steady": _ratio(steady["ray 2"], steady["ray 1"]),
        "overhead_per_episode_s": _less(_per_episode_s(steady["ray 1"]), _per_episode_s(steady["workers 1"])),
        "startup_overhead_s": _less(r1["first_record_s"], w1["first_record_s"]),
        "gap_per_episode_s": {k: _less(_per_episode_s(steady[k]), results[k]["mean_episode_wall_s"])
                              for k in ("ray 1", "workers 1")},
    }
    lacking = [k for k, v in steady.items() if v is None]
    if lacking:
        derived["notes"] = (f"no steady rate for {', '.join(lacking)} (no more episodes than workers): the steady "
                            "figures that need it are null")
    return derived


def _fmt(v: float | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    return "n/a" if v is None else format(v * scale, spec) + unit


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("results_ray_eval.json"))
    a = p.parse_args()
    import ray

    server = PolicyServer(ScriptedPolicy(SPEC), ServeConfig(port=0)).start()
    load_before = os.getloadavg()
    results = {}
    try:
        for name, flags in RUNS.items():
            r = results[name] = run(server.url, flags, a.episodes)
            print(f"{name:>10}: {r['episodes']} episodes in {r['wall_s']:.1f} s = {r['episodes_per_hour']:.0f} "
                  f"episodes/hour (first record at {_fmt(r['first_record_s'], '.1f')} s; steady "
                  f"{_fmt(r['steady_episodes_per_hour'], '.0f')} episodes/hour)"
                  + (f" [{r['note']}]" if "note" in r else ""), flush=True)
    finally:
        server.shutdown()
    derived = derive(results)
    print(f"ray 2 vs workers 2: {_fmt(derived['ray2_vs_workers2_wall'], '.2f', unit='x')} over the command, "
          f"{_fmt(derived['ray2_vs_workers2_steady'], '.2f', unit='x')} steady; ray 2 vs ray 1 steady "
          f"{_fmt(derived['ray2_vs_ray1_steady'], '.2f', unit='x')}")
    print(f"Ray's overhead: {_fmt(derived['overhead_per_episode_s'], '+.0f', 1000)} ms per episode (1 Ray worker vs "
          f"1 process, steady), {_fmt(derived['startup_overhead_s'], '+.1f')} s at start-up (to the first record); "
          f"time between records not in an episode: " + ", ".join(f"{k} {_fmt(v, '+.0f', 1000)} ms" for k, v in
                                                                 derived["gap_per_episode_s"].items()))
    if "notes" in derived:
        print(f"note: {derived['notes']}")
    doc = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": platform.platform(),
           "cpus": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg(),
           "ray": ray.__version__, "python": platform.python_version(), "episodes": a.episodes,
           "policy": "scripted, answering at once (in the bench process)", "suite": "demo (80-step pick_cube, 96x96 "
           "front and wrist views, videos on)", "runs": results, "derived": derived}
    a.out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
