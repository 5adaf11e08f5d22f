"""Evaluation records and their summary.

``DIR/episodes.jsonl`` gets one line per finished episode (appended and flushed at once, so a killed
evaluation loses at most the episodes in flight). The last line of an episode key wins. An episode that
failed because the server could not be reached at all (``infra: true``) is run again on resume; every
other failure (crash mid-episode, timeout, malformed actions, a server error) is the submission's and stays.

``DIR/results.json`` holds per task: episodes, successes, the success rate with its Wilson 95% interval,
the mean of every progress metric, and the per-episode table.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

EPISODES_FILE = "episodes.jsonl"
RESULTS_FILE = "results.json"
Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def read_records(out: Path) -> dict[str, dict[str, Any]]:
    """The finished episodes of ``out/episodes.jsonl`` by key (the last line of a key wins); a line cut off by
    a kill is skipped, any other unreadable line is an error naming it."""
    path = Path(out) / EPISODES_FILE
    records: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return records
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines):  # the last line of a killed run: that episode simply runs again
                continue
            raise ValueError(f"{path}:{i}: not a JSON line") from None
        if not isinstance(rec, dict) or "key" not in rec:
            raise ValueError(f"{path}:{i}: an episode record with a 'key' expected")
        records[rec["key"]] = rec
    return records


def append_record(out: Path, record: dict[str, Any]) -> None:
    path = Path(out) / EPISODES_FILE
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def summarize(records: list[dict[str, Any]], meta: dict[str, Any] | None = None) -> dict[str, Any]:
    tasks: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        tasks.setdefault(r["task"], []).append(r)
    out: dict[str, Any] = {"meta": meta or {}, "tasks": {}}
    total = wins = 0
    for task, recs in sorted(tasks.items()):
        recs = sorted(recs, key=lambda r: (r["robot"], r["scene"], r["seed"]))
        n, k = len(recs), sum(bool(r["success"]) for r in recs)
        lo, hi = wilson(k, n)
        keys = sorted({m for r in recs for m in r.get("progress", {})})
        progress = {m: sum(r.get("progress", {}).get(m, 0.0) for r in recs) / n for m in keys}
        failures: dict[str, int] = {}
        for r in recs:
            if r.get("failure"):
                kind = r["failure"].split(":")[0]
                failures[kind] = failures.get(kind, 0) + 1
        out["tasks"][task] = {"episodes": n, "successes": k, "success_rate": k / n, "ci95": [lo, hi],
                              "mean_progress": progress, "failures": failures,
                              "table": [{f: r.get(f) for f in ("seed", "robot", "scene", "success", "steps",
                                                               "progress", "failure", "video")} for r in recs]}
        total, wins = total + n, wins + k
    lo, hi = wilson(wins, total)
    out["overall"] = {"episodes": total, "successes": wins, "success_rate": wins / total if total else 0.0,
                      "ci95": [lo, hi]}
    return out


def write_results(out: Path, results: dict[str, Any]) -> Path:
    path = Path(out) / RESULTS_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2))
    os.replace(tmp, path)
    return path


def load_results(path: Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no results (run `dostwins eval` first)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("tasks"), dict):
        raise ValueError(f"{path}: not a dostwins results file")
    return data


def success_table(results: dict[str, Any], title: str = "") -> str:
    rows = [f"{'task':<20} {'success':>8} {'95% CI':>15} {'episodes':>9}"]
    entries = list(results["tasks"].items()) + [("overall", results["overall"])]
    for task, t in entries:
        ci = "[{:.0%}, {:.0%}]".format(*t["ci95"])
        rows.append(f"{task:<20} {t['success_rate']:>8.1%} {ci:>15} {t['episodes']:>9}")
    return (f"{title}\n" if title else "") + "\n".join(rows)


def compare(a: dict[str, Any], b: dict[str, Any], names: tuple[str, str] = ("A", "B")) -> str:
    """Two results side by side per task: rates, intervals, the difference, and whether the intervals are
    apart (a difference the episodes support)."""
    rows = [f"{'task':<20} {names[0]:>22} {names[1]:>22} {'B - A':>8}  intervals"]
    for task in sorted(set(a["tasks"]) | set(b["tasks"])):
        ta, tb = a["tasks"].get(task), b["tasks"].get(task)

        def cell(t):
            if t is None:
                return "-"
            return "{:.1%} [{:.0%},{:.0%}] n={}".format(t["success_rate"], *t["ci95"], t["episodes"])

        if ta is None or tb is None:
            rows.append(f"{task:<20} {cell(ta):>22} {cell(tb):>22} {'-':>8}  -")
            continue
        diff = tb["success_rate"] - ta["success_rate"]
        apart = ta["ci95"][1] < tb["ci95"][0] or tb["ci95"][1] < ta["ci95"][0]
        rows.append(f"{task:<20} {cell(ta):>22} {cell(tb):>22} {diff:>+8.1%}  {'apart' if apart else 'overlap'}")
    return "\n".join(rows)
