"""``report.html``: per task, the success rate with its 95% interval (an SVG plot), mean progress, failure
reasons, and the videos of the best and worst episodes; apart from those, the episodes not run (an
unreachable policy server, an evaluator error). One self-contained file beside ``videos/``."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from .results import not_run_count

REPORT_FILE = "report.html"
SAMPLES = 2  # best and worst episodes shown per task


def _plot(tasks: dict[str, Any]) -> str:
    """Horizontal bars of success rate with interval whiskers, one row per task."""
    row, left, width = 28, 170, 420
    h = row * len(tasks) + 30
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{left + width + 80}" height="{h}" '
             f'role="img" aria-label="success rate per task">']
    for x in range(0, 101, 25):
        px = left + width * x / 100
        parts.append(f'<line x1="{px}" y1="0" x2="{px}" y2="{h - 20}" stroke="#ddd"/>'
                     f'<text x="{px}" y="{h - 5}" font-size="11" text-anchor="middle">{x}%</text>')
    for i, (name, t) in enumerate(tasks.items()):
        y = i * row + 6
        lo, hi = t["ci95"]
        parts.append(f'<text x="{left - 8}" y="{y + 14}" font-size="12" text-anchor="end">{html.escape(name)}</text>'
                     f'<rect x="{left}" y="{y}" width="{width * t["success_rate"]:.1f}" height="18" fill="#4c78a8"/>'
                     f'<line x1="{left + width * lo:.1f}" y1="{y + 9}" x2="{left + width * hi:.1f}" y2="{y + 9}" '
                     f'stroke="#222" stroke-width="2"/>'
                     f'<text x="{left + width + 8}" y="{y + 14}" font-size="12">'
                     f'{format(t["success_rate"], ".0%") if t["episodes"] else "-"} (n={t["episodes"]})</text>')
    parts.append("</svg>")
    return "".join(parts)


def _score(r: dict[str, Any]) -> tuple:
    """Best first: successes in fewer steps, then more progress."""
    return (not r["success"], r["steps"] if r["success"] else 0, -sum((r.get("progress") or {}).values()))


def samples(table: list[dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    """The best and the worst episodes that have a video."""
    ranked = sorted((r for r in table if r.get("video")), key=_score)
    if not ranked:
        return []
    picks = [("best", ranked[0])] + ([("worst", ranked[-1])] if len(ranked) > 1 else [])
    return picks[:SAMPLES]


def render(results: dict[str, Any]) -> str:
    meta = results.get("meta", {})
    o = results["overall"]
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>dostwins evaluation</title><style>"
           "body{font-family:sans-serif;margin:2em;max-width:1000px}table{border-collapse:collapse}"
           "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}video{width:320px;margin-right:1em}"
           "</style></head><body>",
           f"<h1>Evaluation: suite {html.escape(str(meta.get('suite', '')))}</h1>",
           f"<p>policy <b>{html.escape(str(meta.get('policy', '')))}</b> ({html.escape(str(meta.get('model', '')))})"
           f", scheme {html.escape(str(meta.get('scheme', '')))}; overall success {o['success_rate']:.1%} "
           f"[{o['ci95'][0]:.1%}, {o['ci95'][1]:.1%}] over {o['episodes']} episodes.{_not_run_note(o)}</p>",
           _plot(results["tasks"])]
    for name, t in results["tasks"].items():
        out.append(f"<h2>{html.escape(name)}</h2><p>success {t['success_rate']:.1%} (95% CI {t['ci95'][0]:.1%} - "
                   f"{t['ci95'][1]:.1%}), {t['successes']}/{t['episodes']}{_not_run_note(t)}</p>")
        if t["mean_progress"]:
            out.append("<p>mean progress: " + ", ".join(f"{html.escape(k)} {v:.2f}" for k, v in
                                                       t["mean_progress"].items()) + "</p>")
        if t["failures"]:
            out.append("<p>failures: " + ", ".join(f"{html.escape(k)} x{v}" for k, v in t["failures"].items()) + "</p>")
        for label, r in samples(t["table"]):
            out.append(f"<figure style='display:inline-block'><video src='{html.escape(r['video'])}' controls muted "
                       f"loop></video><figcaption>{label}: seed {r['seed']}, "
                       f"{'success' if r['success'] else 'failure'} in {r['steps']} steps</figcaption></figure>")
        out.append("<details><summary>episodes</summary><table><tr><th>seed</th><th>robot</th><th>success</th>"
                   "<th>steps</th><th>progress</th><th>failure</th></tr>")
        for r in t["table"]:
            prog = ", ".join(f"{k} {v:.2f}" for k, v in (r.get("progress") or {}).items())
            out.append(f"<tr><td>{r['seed']}</td><td>{html.escape(r['robot'])}</td>"
                       f"<td>{'yes' if r['success'] else 'no'}</td><td>{r['steps']}</td><td>{html.escape(prog)}</td>"
                       f"<td>{html.escape(r.get('failure') or '')}</td></tr>")
        out.append("</table></details>")
        if not_run_count(t):
            out.append("<details><summary>episodes not run</summary><table><tr><th>seed</th><th>robot</th>"
                       "<th>why</th></tr>")
            out += [f"<tr><td>{r['seed']}</td><td>{html.escape(r['robot'])}</td>"
                    f"<td>{html.escape(r.get('infra_error') or '')}</td></tr>" for r in t["not_run"]["table"]]
            out.append("</table></details>")
    out.append("</body></html>")
    return "\n".join(out)


def _not_run_note(t: dict[str, Any]) -> str:
    """What the success rate does not count: the episodes not run, with their reasons."""
    if not not_run_count(t):
        return ""
    why = ", ".join(f"{html.escape(k)} x{v}" for k, v in t["not_run"]["reasons"].items())
    return (f" <b>{not_run_count(t)} episodes not run</b> ({why}; not counted: rerun with --resume "
            f"to score them).")


def write_report(out: Path, results: dict[str, Any]) -> Path:
    path = Path(out) / REPORT_FILE
    path.write_text(render(results))
    return path
