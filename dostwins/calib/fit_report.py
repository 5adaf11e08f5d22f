"""``report.html`` of a controller calibration: the fitted parameters with their intervals and status, the RMSE
table, and per joint the held-out tracking (measured, nominal twin, calibrated twin) and the twins' errors over
time. One self-contained file: the plots are PNGs (matplotlib) inlined as data URLs, no scripts, no network."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from dexvla.data.fsio import write_atomic

from .rollouts import TwinReplay

REPORT_FILE = "report.html"
MAX_SEGMENTS = 3  # held-out segments plotted


def _figure(replay: TwinReplay, segs: list[int], before: list[np.ndarray], after: list[np.ndarray]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = replay.columns
    shown = segs[:MAX_SEGMENTS]
    fig, axes = plt.subplots(len(cols), 2, figsize=(13, 2.0 * len(cols)), squeeze=False, sharex=True)
    for j, name in enumerate(cols):
        ax, ex = axes[j]
        for n, s in enumerate(shown):
            t = replay.times(s)
            meas = replay.measured(s)[:, j]
            lab = n == 0
            ax.plot(t, meas, color="k", lw=1.2, label="measured" if lab else None)
            ax.plot(t, before[s][:, j], color="#d62728", lw=0.9, ls="--", label="nominal twin" if lab else None)
            ax.plot(t, after[s][:, j], color="#1f77b4", lw=0.9, label="calibrated twin" if lab else None)
            ex.plot(t, before[s][:, j] - meas, color="#d62728", lw=0.8, label="nominal - measured" if lab else None)
            ex.plot(t, after[s][:, j] - meas, color="#1f77b4", lw=0.8, label="calibrated - measured" if lab else None)
        unit = "opening" if j >= replay.n_arm else "rad"
        ax.set_ylabel(f"{name}\n({unit})", fontsize=8)
        ex.set_ylabel("error", fontsize=8)
        ex.axhline(0, color="#999", lw=0.5)
        for a in (ax, ex):
            a.tick_params(labelsize=7)
            a.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7, loc="upper right")
            ex.legend(fontsize=7, loc="upper right")
    axes[-1][0].set_xlabel("log time (s)", fontsize=8)
    axes[-1][1].set_xlabel("log time (s)", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def write_report(folder: Path, doc: dict[str, Any], replay: TwinReplay, segs: list[int],
                 before: list[np.ndarray], after: list[np.ndarray]) -> Path:
    """``folder/report.html`` for the fit.json document ``doc``; plots of segments ``segs`` (the held-out ones)."""
    folder.mkdir(parents=True, exist_ok=True)
    png = _figure(replay, segs, before, after)
    rows = []
    for name, p in doc["parameters"].items():
        ci = "-" if p["ci95_half_width"] is None else f"&plusmn;{p['ci95_half_width']:.3g}"
        cls = {"identified": "ok", "weak": "weak", "not identified": "bad"}[p["status"]]
        rows.append(f"<tr><td>{html.escape(name)}</td><td>{_fmt(p['nominal'])}</td><td>{_fmt(p['value'])}</td>"
                    f"<td>{ci}</td><td class='{cls}'>{html.escape(p['status'])}</td>"
                    f"<td>{html.escape(p.get('note', ''))}</td></tr>")
    held = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in doc["held"].items())
    rm = []
    for col in replay.columns:
        cells = [_fmt(doc["rmse"][part][when][col]) for part in ("train", "holdout") for when in ("before", "after")]
        rm.append(f"<tr><td>{html.escape(col)}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    a = doc["arm_rmse"]
    factor = doc["holdout_rmse_factor"]
    summary = (f"{len(doc['logs'])} log(s), {doc['segments']['count']} segments "
               f"({len(doc['segments']['train'])} training, {len(doc['segments']['holdout'])} held out); "
               f"{doc['iterations']} iterations, {doc['replays']} replays, {doc['seconds']:.0f} s. "
               f"Arm joint RMSE on held-out segments: {_fmt(a['holdout']['before'])} rad nominal, "
               f"{_fmt(a['holdout']['after'])} rad calibrated" + (f" ({factor:.1f}x lower)." if factor else "."))
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Controller calibration: {html.escape(doc['robot'])}</title>
<style>body{{font-family:sans-serif;margin:24px;max-width:1100px}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} td:first-child,th:first-child{{text-align:left}}
.ok{{color:#1a7f37}} .weak{{color:#9a6700}} .bad{{color:#cf222e}} img{{max-width:100%}}</style></head><body>
<h1>Controller calibration: {html.escape(doc['robot'])} in {html.escape(doc['scene'])}</h1>
<p>{html.escape(summary)}</p>
<p>Calibration file: <code>{html.escape(doc['calibration'])}</code> (nominal: {html.escape(doc['nominal'])}).</p>
<h2>Parameters</h2>
<table><tr><th>parameter</th><th>nominal</th><th>fitted</th><th>95% interval</th><th>status</th><th>note</th></tr>
{''.join(rows)}</table>
<ul>{held}</ul>
<h2>Joint RMSE (rad; gripper: opening)</h2>
<table><tr><th>joint</th><th>train, nominal</th><th>train, calibrated</th><th>held out, nominal</th>
<th>held out, calibrated</th></tr>{''.join(rm)}</table>
<h2>Tracking on held-out segments</h2>
<p>Measured joints, and the twin replaying the logged commands from the measured initial state, with the nominal
and the calibrated drive (left); the twins' errors (right).</p>
<img alt="tracking per joint" src="data:image/png;base64,{png}">
</body></html>
"""
    path = folder / REPORT_FILE
    write_atomic(path, page)
    return path
