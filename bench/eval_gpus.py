"""Evaluation over the GPUs of one host (issue #19): episodes/hour of ``dostwins eval CKPT... --gpus 1`` against
``--gpus N`` (one ``dexvla serve`` child per GPU, the twin workers' episodes spread over them), and the ratio.

On a host with N GPUs (a real checkpoint; several are evaluated one after another, each on all the GPUs, as the
command does)::

    python bench/eval_gpus.py --checkpoint RUN/checkpoint-2000 [RUN/checkpoint-4000 ...] --gpus 8 \\
        [--suite demo --episodes 64 --workers-per-server 2] [--out bench/results_eval_gpus.json]

``--gpus`` defaults to every GPU this process sees (``CUDA_VISIBLE_DEVICES`` picks them). Without a GPU, the same
measurement with N servers on the CPU (``--servers``, each server on every core: the ratio says little there; it
checks the script and the path)::

    python bench/eval_gpus.py --servers 2 --device cpu --scripted --episodes 4 --max-steps 8 --out /tmp/eval_gpus.json

Each configuration is the command itself (``python -m dostwins.cli eval ...``, a process of its own: its servers'
start-up included) into a scratch folder, with ``--workers`` = ``--workers-per-server`` x servers, so that both runs
keep their servers equally busy. This process watches the ``episodes.jsonl`` files grow (every 20 ms) and reports per
run, as ``bench/ray_eval.py`` does: the command's wall time and episodes/hour over it (start-up included), the seconds
to the first record, and per checkpoint the steady episodes/hour after the start-up (the records after the first k,
k the workers, over the time from the k-th record to the last); the episodes each server ran (the records' ``server``
and ``gpu``); and whether the two runs scored every episode alike (same steps, success and progress: a deterministic
policy on the same kind of card should). The ratios: ``--gpus N`` over ``--gpus 1``, on the wall and steady.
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

from record_watch import run_watched, steady_rate  # noqa: E402

# the scripted policy of --scripted: holds still (no model, no GPU), 80-step pick-cube episodes with two 96x96 views
SCRIPTED = {"state_dim": 7, "horizon": 8, "rate": 0.0, "gripper_dims": [6], "gripper": 1.0,
            "cameras": ["front", "wrist"], "camera_size": [96, 96], "controller": "ee_abs"}


def run(submission: list[str], pin: str, servers: int, workers: int, flags: list[str]) -> dict:
    """One ``dostwins eval`` run on ``servers`` servers (``pin``: ``--gpus`` or ``--servers``): its wall time, the
    time (from its start) of every record per checkpoint folder, and the records."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        cmd = [sys.executable, "-m", "dostwins.cli", "eval", *submission, pin, str(servers), "--workers", str(workers),
               "--out", str(out), *flags]
        wall, times, recs = run_watched(cmd, out)
    n = sum(len(r) for r in recs.values())
    per = {}
    for name, rs in recs.items():
        t = times.get(name, [])
        steady = steady_rate(t, workers)  # workers episodes at a time: the first records end the start-up
        per[name] = {"episodes": len(rs), "first_record_s": t[0] if t else None, "steady_episodes_per_hour": steady,
                     "mean_episode_wall_s": sum(r["wall_s"] for r in rs) / max(1, len(rs)),
                     "episodes_per_server": _count(f"{r.get('server')} (gpu {r.get('gpu')})" for r in rs),
                     "not_run": sum(bool(r["infra_error"]) for r in rs), "record_times_s": t}
    steady = [p["steady_episodes_per_hour"] for p in per.values()]
    return {"command": cmd[1:], "servers": servers, "workers": workers, "episodes": n, "wall_s": wall,
            "episodes_per_hour": n / wall * 3600, "checkpoints": per,
            "steady_episodes_per_hour": sum(steady) / len(steady) if steady and None not in steady else None,
            "scores": {name: sorted((r["key"], r["steps"], r["success"], json.dumps(r["progress"], sort_keys=True))
                                    for r in rs) for name, rs in recs.items()}}


def _count(items) -> dict[str, int]:  # noqa: ANN001
    out: dict[str, int] = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return out


def _gpus() -> tuple[int, list[str]]:
    """The GPUs this process sees: their count and names."""
    try:
        import torch
    except ModuleNotFoundError:
        return 0, []
    n = torch.cuda.device_count()
    return n, [torch.cuda.get_device_name(i) for i in range(n)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", nargs="+", type=Path, help="checkpoint folder(s), evaluated one after another")
    what.add_argument("--scripted", action="store_true", help="a scripted policy instead (no model: checks the path)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--gpus", type=int, help="N: --gpus 1 against --gpus N (default: every GPU this process sees)")
    where.add_argument("--servers", type=int, help="N: --servers 1 against --servers N, unpinned (with --device cpu "
                                                   "on a machine without GPUs)")
    p.add_argument("--device", default="auto", help="the checkpoint servers' --device (default: auto)")
    p.add_argument("--suite", default="demo")
    p.add_argument("--episodes", type=int, default=64, help="episodes per suite entry (default: 64)")
    p.add_argument("--max-steps", type=int, help="cap every episode (default: the task's horizon)")
    p.add_argument("--workers-per-server", type=int, default=2, help="twin worker processes per server (default: 2)")
    p.add_argument("--video", action="store_true", help="record the episodes' videos (default: off)")
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("results_eval_gpus.json"))
    a = p.parse_args()
    count, names = _gpus()
    pin, n = ("--servers", a.servers) if a.servers is not None else ("--gpus", a.gpus if a.gpus is not None else count)
    if n < 2:
        p.error(f"{pin} {n}: give N >= 2 servers to compare with 1 (this machine sees {count} GPUs; without GPUs use "
                f"--servers N --device cpu)")
    submission = (["--scripted", json.dumps(SCRIPTED)] if a.scripted else
                  [*map(str, a.checkpoint), "--device", a.device])
    flags = ["--suite", a.suite, "--episodes", str(a.episodes), *(["--max-steps", str(a.max_steps)] if a.max_steps
                                                                  else []), *([] if a.video else ["--no-video"])]
    load_before = os.getloadavg()
    runs = {}
    for k in (1, n):
        r = runs[f"{pin} {k}"] = run(submission, pin, k, a.workers_per_server * k, flags)
        steady = r["steady_episodes_per_hour"] or float("nan")
        print(f"{pin} {k} ({r['workers']} workers): {r['episodes']} episodes in {r['wall_s']:.1f} s = "
              f"{r['episodes_per_hour']:.0f} episodes/hour (steady {steady:.0f}); per server: "
              + "; ".join(f"{c}: {v['episodes_per_server']}" for c, v in r["checkpoints"].items()), flush=True)
    one, many = runs[f"{pin} 1"], runs[f"{pin} {n}"]
    ratio = {"wall": many["episodes_per_hour"] / one["episodes_per_hour"],
             "steady": (many["steady_episodes_per_hour"] / one["steady_episodes_per_hour"]
                        if many["steady_episodes_per_hour"] and one["steady_episodes_per_hour"] else None)}
    same = one["scores"] == many["scores"]
    print(f"{pin} {n} vs {pin} 1: {ratio['wall']:.2f}x episodes/hour over the command, "
          f"{ratio['steady'] or float('nan'):.2f}x steady; every episode scored alike: {same}")
    for r in runs.values():
        del r["scores"]
    doc = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": platform.platform(),
           "cpus": os.cpu_count(), "gpus": names, "load_before": load_before, "load_after": os.getloadavg(),
           "python": platform.python_version(), "submission": "scripted (holds still)" if a.scripted else
           [str(c.resolve()) for c in a.checkpoint], "suite": a.suite, "episodes_per_entry": a.episodes,
           "max_steps": a.max_steps, "video": a.video, "workers_per_server": a.workers_per_server, "runs": runs,
           "ratio": ratio, "same_scores": same}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
