"""Evaluation records and their summary.

``DIR/episodes.jsonl`` gets one line per finished episode (appended and fsynced at once by
:func:`dexvla.data.fsio.append_line`, which first cuts off a line torn by a kill, so a killed evaluation
loses at most the episodes in flight). The last line of an episode key wins. A record's ``failure`` is
the submission's (a crash of a server the evaluator runs, a timeout, malformed actions, a server error)
and stays; its ``infra_error`` says the episode could not be scored for a reason that is not the
submission's (the policy server at a URL unreachable or gone, an evaluator error): such an episode is
not counted and is run again on resume.

An episode that ran out of steps has the failure ``horizon reached: ...`` with the progress it reached
(records written before that reason existed get it when read).

``DIR/results.json`` holds per task: the episodes scored, successes, the success rate with its Wilson 95%
interval, the mean of every progress metric, the per-episode table, and apart from those the episodes
``not_run`` (count, reasons, table), and ``infra_retries``: the attempts of its episodes that a lost worker or
node ended before they ran again (Ray's task retries; 0 on the other paths; records from before count 0).

Two success rates are told apart by Newcombe's hybrid score interval for their difference (built from the
two Wilson intervals; Newcombe 1998, method 10): when it holds 0 the episodes do not distinguish them.
:func:`compare` (``dostwins eval compare``) and the end-to-end demo give that one verdict.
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
HORIZON = "horizon reached"  # the failure kind of an episode that ran out of steps
NOT_DISTINGUISHABLE = "not distinguishable"  # the verdict on two success rates the episodes do not tell apart


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def horizon_reason(steps: int, progress: dict[str, float], limit: str = "") -> str:
    """The failure of an episode that ran out of steps: ``horizon reached: not done after 24 steps (max_steps
    24); progress lifted 0.00, reach 0.41``."""
    reached = ", ".join(f"{k} {float(v):.2f}" for k, v in (progress or {}).items()) or "none measured"
    return f"{HORIZON}: not done after {steps} steps" + (f" ({limit})" if limit else "") + f"; progress {reached}"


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
    """Records written before ``infra_error``: ``infra: true`` with the reason in ``failure``; before the
    ``horizon reached`` reason: an episode that ran steps and neither succeeded nor failed otherwise."""
    if "infra" in rec:
        infra = rec.pop("infra")
        if infra and not rec.get("infra_error"):
            rec["infra_error"], rec["failure"] = rec.get("failure") or "unreachable", None
    rec.setdefault("infra_error", None)
    if not rec.get("success") and not rec.get("failure") and not rec["infra_error"] and rec.get("steps"):
        rec["failure"] = horizon_reason(rec["steps"], rec.get("progress") or {})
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
    total = wins = retries = 0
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
                                                    for r in not_run]},
                              "infra_retries": sum(int(r.get("infra_retries", 0)) for r in recs + not_run)}
        total, wins = total + n, wins + k
        retries += out["tasks"][task]["infra_retries"]
        not_run_all += not_run
    lo, hi = wilson(wins, total)
    out["overall"] = {"episodes": total, "successes": wins, "success_rate": wins / total if total else 0.0,
                      "ci95": [lo, hi], "not_run": {"episodes": len(not_run_all),
                                                    "reasons": _kinds(r["infra_error"] for r in not_run_all)},
                      "infra_retries": retries}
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


def rate_difference(k_a: int, n_a: int, k_b: int, n_b: int, z: float = Z95) -> tuple[float, float, float]:
    """``(d, lo, hi)``: the difference ``d`` of success rates B - A and Newcombe's hybrid score interval for it
    (95% by default): ``lo = d - sqrt((p_b - l_b)^2 + (u_a - p_a)^2)``, ``hi = d + sqrt((u_b - p_b)^2 + (p_a -
    l_a)^2)`` with ``[l, u]`` each rate's Wilson interval. ``(0, -1, 1)`` when either has no episodes."""
    if n_a == 0 or n_b == 0:
        return 0.0, -1.0, 1.0
    p_a, p_b = k_a / n_a, k_b / n_b
    (l_a, u_a), (l_b, u_b) = wilson(k_a, n_a, z), wilson(k_b, n_b, z)
    d = p_b - p_a
    return d, d - math.hypot(p_b - l_b, u_a - p_a), d + math.hypot(u_b - p_b, p_a - l_a)


def verdict(a: dict[str, Any], b: dict[str, Any], names: tuple[str, str] = ("A", "B")) -> str:
    """What the episodes of two summaries (a task's or ``overall``) support: ``"B is better"``, ``"A is better"``
    or ``"not distinguishable"`` (the 95% interval of the difference holds 0), by :func:`rate_difference`."""
    _d, lo, hi = rate_difference(a["successes"], a["episodes"], b["successes"], b["episodes"])
    if lo > 0:
        return f"{names[1]} is better"
    if hi < 0:
        return f"{names[0]} is better"
    return NOT_DISTINGUISHABLE


def compare(a: dict[str, Any], b: dict[str, Any], names: tuple[str, str] = ("A", "B")) -> str:
    """Two results side by side per task and overall: rates with their intervals, the difference B - A with its
    95% interval, and the :func:`verdict` the episodes support."""
    rows = [f"{'task':<20} {names[0]:>22} {names[1]:>22} {'B - A [95% CI]':>26}  verdict"]
    tasks = [(t, a["tasks"].get(t), b["tasks"].get(t)) for t in sorted(set(a["tasks"]) | set(b["tasks"]))]
    for task, ta, tb in tasks + [("overall", a.get("overall"), b.get("overall"))]:
        if ta is None or tb is None or not ta["episodes"] or not tb["episodes"]:
            rows.append(f"{task:<20} {_cell(ta):>22} {_cell(tb):>22} {'-':>26}  -")
            continue
        d, lo, hi = rate_difference(ta["successes"], ta["episodes"], tb["successes"], tb["episodes"])
        diff = f"{d:+.1%} [{lo:+.1%},{hi:+.1%}]"
        rows.append(f"{task:<20} {_cell(ta):>22} {_cell(tb):>22} {diff:>26}  {verdict(ta, tb, names)}")
    return "\n".join(rows)


def _cell(t: dict[str, Any] | None) -> str:
    if t is None:
        return "-"
    return "{:.1%} [{:.0%},{:.0%}] n={}".format(t["success_rate"], *t["ci95"], t["episodes"])
