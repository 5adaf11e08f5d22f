"""Evaluation records and their summary.

``DIR/episodes.jsonl`` gets one line per finished episode (appended and fsynced at once by
:func:`dexvla.data.fsio.append_line`, which first cuts off a line torn by a kill, so a killed evaluation
loses at most the episodes in flight). The last line of an episode key wins. A record's ``failure`` is
the submission's (a crash of a server the evaluator runs, a timeout, malformed actions, a server error)
and stays; its ``infra_error`` says the episode could not be scored for a reason that is not the
submission's (the policy server at a URL unreachable or gone, an evaluator error): such an episode is
not counted and is run again on resume.

``DIR/results.json`` holds per task: the episodes scored, successes, the success rate with its Wilson 95%
interval, the mean of every progress metric, the per-episode table, and apart from those the episodes
``not_run`` (count, reasons, table).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from dexvla.data.fsio import BadLine, append_line, read_jsonl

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
    """The finished episodes of ``out/episodes.jsonl`` by key (the last line of a key wins); a last line
    without its newline (torn by a kill: :func:`append_record` cuts it off) is skipped, any other unreadable
    line is an error naming it."""
    path = Path(out) / EPISODES_FILE
    records: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return records
    try:
        lines = read_jsonl(path)
    except BadLine as e:
        raise ValueError(f"{path}:{e.line}: not a JSON line (delete it to run its episode again)") from None
    for i, rec in lines:
        if not isinstance(rec, dict) or "key" not in rec:
            raise ValueError(f"{path}:{i}: an episode record with a 'key' expected")
        records[rec["key"]] = _upgrade(rec)
    return records


def _upgrade(rec: dict[str, Any]) -> dict[str, Any]:
    """Records written before ``infra_error``: ``infra: true`` with the reason in ``failure``."""
    if "infra" in rec:
        infra = rec.pop("infra")
        if infra and not rec.get("infra_error"):
            rec["infra_error"], rec["failure"] = rec.get("failure") or "unreachable", None
    rec.setdefault("infra_error", None)
    return rec


def append_record(out: Path, record: dict[str, Any]) -> None:
    append_line(Path(out) / EPISODES_FILE, json.dumps(record))


def reason_kind(reason: str | None) -> str:
    """``"connection lost"`` of ``"connection lost: ConnectionRefusedError: ... at step 8"``."""
    return (reason or "").split(":")[0]


def summarize(records: list[dict[str, Any]], meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Per task and overall: success rate and interval, progress and failures over the scored episodes; the
    episodes with an ``infra_error`` apart, under ``not_run``."""
    tasks: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        tasks.setdefault(r["task"], []).append(r)
    out: dict[str, Any] = {"meta": meta or {}, "tasks": {}}
    total = wins = 0
    not_run_all: list[dict[str, Any]] = []
    for task, recs in sorted(tasks.items()):
        recs = sorted(recs, key=lambda r: (r["robot"], r["scene"], r["seed"]))
        not_run = [r for r in recs if r.get("infra_error")]
        recs = [r for r in recs if not r.get("infra_error")]
        n, k = len(recs), sum(bool(r["success"]) for r in recs)
        lo, hi = wilson(k, n)
        keys = sorted({m for r in recs for m in r.get("progress", {})})
        progress = {m: sum(r.get("progress", {}).get(m, 0.0) for r in recs) / n for m in keys}
        out["tasks"][task] = {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [lo, hi],
                              "mean_progress": progress, "failures": _kinds(r.get("failure") for r in recs),
                              "table": [{f: r.get(f) for f in ("seed", "robot", "scene", "success", "steps",
                                                               "progress", "failure", "video")} for r in recs],
                              "not_run": {"episodes": len(not_run),
                                          "reasons": _kinds(r["infra_error"] for r in not_run),
                                          "table": [{f: r.get(f) for f in ("seed", "robot", "scene", "infra_error")}
                                                    for r in not_run]}}
        total, wins = total + n, wins + k
        not_run_all += not_run
    lo, hi = wilson(wins, total)
    out["overall"] = {"episodes": total, "successes": wins, "success_rate": wins / total if total else 0.0,
                      "ci95": [lo, hi], "not_run": {"episodes": len(not_run_all),
                                                    "reasons": _kinds(r["infra_error"] for r in not_run_all)}}
    return out


def _kinds(reasons: Any) -> dict[str, int]:
    counts: dict[str, int] = {}
    for reason in reasons:
        if reason:
            counts[reason_kind(reason)] = counts.get(reason_kind(reason), 0) + 1
    return counts


def not_run_count(t: dict[str, Any]) -> int:
    """Episodes of a task's (or the overall) summary that were not scored; 0 for results from before."""
    return int(t.get("not_run", {}).get("episodes", 0))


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
    """Success rate, interval and episodes scored per task; episodes not run in a column of their own."""
    rows = [f"{'task':<20} {'success':>8} {'95% CI':>15} {'episodes':>9} {'not run':>8}"]
    entries = list(results["tasks"].items()) + [("overall", results["overall"])]
    for task, t in entries:
        if t["episodes"]:
            rate, ci = f"{t['success_rate']:.1%}", "[{:.0%}, {:.0%}]".format(*t["ci95"])
        else:
            rate, ci = "-", "-"
        rows.append(f"{task:<20} {rate:>8} {ci:>15} {t['episodes']:>9} {not_run_count(t) or '-':>8}")
    return (f"{title}\n" if title else "") + "\n".join(rows)


SERVER_GONE = ("unreachable", "connection lost")  # infra_error kinds of a policy server that went away


def not_run_line(results: dict[str, Any]) -> str | None:
    """One line on the episodes not run and why (None if every episode was scored)."""
    nr = results["overall"].get("not_run", {})
    if not nr.get("episodes"):
        return None
    reasons = dict(nr["reasons"])
    gone = sum(reasons.pop(k, 0) for k in SERVER_GONE)
    parts = [f"the policy server at {results['meta'].get('submission', '?')} was unreachable"] if gone else []
    parts += [f"{k} x{v}" for k, v in reasons.items()]
    if len(parts) > 1 and gone:
        parts[0] += f" x{gone}"
    n = nr["episodes"]
    return f"{n} episode{'s' if n != 1 else ''} not run: {', '.join(parts)}; rerun with --resume"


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
