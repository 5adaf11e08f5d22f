"""A ``dostwins eval`` command run as a process of its own while its ``episodes.jsonl`` files are watched: the time
(from the command's start) at which every record appeared, per results folder. Shared by the evaluation benchmarks
(bench/ray_eval.py, bench/eval_gpus.py)."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path


def run_watched(cmd: list[str], out: Path, every: float = 0.02) -> tuple[float, dict[str, list[float]],
                                                                        dict[str, list[dict]]]:
    """Run ``cmd`` (which writes its results under ``out``), looking at every ``episodes.jsonl`` below ``out`` each
    ``every`` seconds. Returns (wall seconds, {results folder name: the times its records appeared}, {results
    folder name: its records}); a RuntimeError with the command's stderr when it fails."""
    times: dict[str, list[float]] = {}
    done = threading.Event()

    def watch() -> None:
        seen: dict[Path, int] = {}
        while not done.is_set():
            for path in out.glob("**/episodes.jsonl"):
                n = path.read_bytes().count(b"\n")
                times.setdefault(path.parent.name, []).extend([time.perf_counter() - t0] * (n - seen.get(path, 0)))
                seen[path] = max(seen.get(path, 0), n)
            time.sleep(every)

    t0 = time.perf_counter()
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    done.set()
    watcher.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    recs = {path.parent.name: [json.loads(line) for line in path.read_text().splitlines()]
            for path in out.glob("**/episodes.jsonl")}
    return wall, times, recs


def steady_rate(times: list[float], k: int) -> float | None:
    """Episodes/hour after the start-up: the records after the first ``k`` (``k`` episodes at a time) over the time
    from the k-th record to the last; None with no more than ``k`` records (no record after the start-up's)."""
    if k < 1 or len(times) <= k or times[-1] <= times[k - 1]:
        return None
    return (len(times) - k) / (times[-1] - times[k - 1]) * 3600
