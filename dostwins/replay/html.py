"""``report.html``: a replay's report as one self-contained page (inline SVG plots, frames as embedded PNGs; no
scripts, no network): the verdict, joint traces recorded vs twin, errors over time against their thresholds,
PSNR/SSIM over time and the worst frames of each camera (recorded | twin | difference). ``index.html`` links the
reports of a dataset's episodes."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from .plots import COLOURS, Line, line_plot
from .run import Replayed
from .video import DIFF_GAIN, difference

STYLE = ("body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;margin:0.5em 0}"
         "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;text-align:right}th{background:#f4f4f4}"
         "td:first-child,th:first-child{text-align:left}.grid{display:flex;flex-wrap:wrap;gap:6px}"
         ".ok{color:#2a7a2a}.bad{color:#b22}figure{display:inline-block;margin:4px}figcaption{font-size:12px}"
         "img{image-rendering:pixelated}")


def _e(x: Any) -> str:
    return html.escape(str(x))


def _num(v: float | None, fmt: str = ".4g") -> str:
    return "-" if v is None else format(v, fmt)


def _png(img: np.ndarray, scale: int) -> str:
    from PIL import Image

    im = Image.fromarray(img)
    if scale > 1:
        im = im.resize((img.shape[1] * scale, img.shape[0] * scale), Image.NEAREST)
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _verdict(rep: dict[str, Any]) -> str:
    parts = []
    s = rep["sim"]
    if s is not None:
        parts.append(f"<span class='ok'>sim state bit-exact at all {s['compared']} steps</span>" if s["bit_exact"] else
                     f"<span class='bad'>sim state differs from step {s['first_mismatch']}</span> "
                     f"({s['exact']}/{s['compared']} steps equal; qpos by up to {s['max_qpos_diff']:.3g})")
    fe = rep["motion"]["first_exceed"]
    parts.append("<span class='ok'>no error over its threshold</span>" if fe is None else
                 f"<span class='bad'>first over a threshold at step {fe['step']}</span>: {_e(fe['what'])} "
                 f"{fe['value']:.4g} &gt; {fe['threshold']:g}")
    sc = rep["success"]
    yn = {True: "success", False: "failure", None: "unknown"}
    if sc["replay"] is not None:
        cls = "ok" if sc["replay"] == sc["recorded"] else "bad"
        parts.append(f"task: recorded <b>{yn[sc['recorded']]}</b>, replay <b class='{cls}'>{yn[sc['replay']]}</b>")
    v = rep["visual"]
    if v is not None:
        parts.append(f"PSNR {_num(v['psnr_mean'], '.2f')} dB, SSIM {_num(v['ssim_mean'], '.4f')} (mean over cameras)")
    return "<p>" + "; ".join(parts) + ".</p>"


def _motion(rep: dict[str, Any]) -> list[str]:
    m, se, th = rep["motion"], rep["series"], rep["thresholds"]
    fe = m["first_exceed"]
    mark = fe["step"] if fe else None
    out = ["<h2>Motion</h2><table><tr><th>quantity</th><th>RMSE</th><th>mean</th><th>max</th><th>at step</th></tr>"]

    def row(label: str, v: dict[str, Any]) -> None:
        out.append(f"<tr><td>{_e(label)}</td><td>{_num(v['rmse'])}</td><td>{_num(v['mean'])}</td>"
                   f"<td>{_num(v['max'])}</td><td>{v['max_step'] if v['max'] else '-'}</td></tr>")

    if m["joints"] is not None:
        for j in m["joints"]["per_joint"]:
            row(f"{j['name']} (rad)", j)
    for e in m["ee"]:
        arm = "" if e["arm"] == "arm" else f" {e['arm']}"
        row(f"tool position{arm} (mm)", e["pos_mm"])
        row(f"tool orientation{arm} (deg)", e["rot_deg"])
    for g in m["gripper"]:
        row("gripper" + ("" if g["arm"] == "arm" else f" {g['arm']}"), g)
    for name, o in (rep["objects"] or {}).items():
        row(f"{name} position (mm)", o["pos_mm"])
        row(f"{name} orientation (deg)", o["rot_deg"])
    out.append("</table>")
    if se["joints_recorded"] is not None:
        rec, twin = np.asarray(se["joints_recorded"]), np.asarray(se["joints_twin"])
        out.append("<h3>Joint traces (recorded solid, twin dashed)</h3><div class='grid'>")
        for k, name in enumerate(se["joint_names"]):
            out.append(line_plot([Line("recorded", rec[:, k], COLOURS[0]), Line("twin", twin[:, k], COLOURS[1], True)],
                                 f"{name} (rad)", width=350, height=140, mark_x=mark))
        out.append("</div>")
    grec, gtwin = np.asarray(se["gripper_recorded"]), np.asarray(se["gripper_twin"])
    out.append("<div class='grid'>")
    for a, arm in enumerate(e["arm"] for e in m["ee"]):
        out.append(line_plot([Line("recorded", grec[:, a], COLOURS[0]), Line("twin", gtwin[:, a], COLOURS[1], True)],
                             "gripper" + ("" if arm == "arm" else f" {arm}") + " (0 closed, 1 open)", width=350,
                             height=140, mark_x=mark))
    out.append("</div><h3>Errors over time (threshold dashed red, first step over it marked)</h3><div class='grid'>")
    if se["joint_error"] is not None:
        err = np.abs(np.asarray(se["joint_error"]))
        out.append(line_plot([Line(n, err[:, k], COLOURS[k % len(COLOURS)]) for k, n in enumerate(se["joint_names"])],
                             "|joint error| (rad)", hline=th["joint_rad"], mark_x=mark))
    arms = [e["arm"] for e in m["ee"]]
    for key, label, limit in (("ee_pos_mm", "tool position error (mm)", th["ee_pos_mm"]),
                              ("ee_rot_deg", "tool orientation error (deg)", th["ee_rot_deg"]),
                              ("gripper_error", "gripper error", th["gripper"])):
        v = np.asarray(se[key])
        out.append(line_plot([Line(a, v[:, i], COLOURS[i]) for i, a in enumerate(arms)], label, hline=limit,
                             mark_x=mark))
    if se["objects_pos_mm"]:
        out.append(line_plot([Line(n, v, COLOURS[i % len(COLOURS)]) for i, (n, v) in
                              enumerate(se["objects_pos_mm"].items())], "object position error (mm)",
                             hline=th["object_mm"], mark_x=mark))
    out.append("</div>")
    return out


def _visual(rep: dict[str, Any], r: Replayed | None) -> list[str]:
    v = rep["visual"]
    if v is None:
        return ["<h2>Frames</h2><p>not rendered (motion only).</p>"]
    out = ["<h2>Frames</h2><table><tr><th>camera</th><th>PSNR mean (dB)</th><th>min</th><th>SSIM mean</th><th>min</th>"
           "<th>format floor (dB)</th><th>worst steps</th></tr>"]
    for cam, c in v["cameras"].items():
        out.append(f"<tr><td>{_e(cam)}</td><td>{_num(c['psnr']['mean'], '.2f')}</td>"
                   f"<td>{_num(c['psnr']['min'], '.2f')}</td><td>{_num(c['ssim']['mean'], '.4f')}</td>"
                   f"<td>{_num(c['ssim']['min'], '.4f')}</td><td>{_num(c['format_floor_psnr'], '.2f')}</td>"
                   f"<td>{', '.join(map(str, c['worst_frames'])) or '-'}</td></tr>")
    out.append("</table><p>The format floor is the PSNR of the twin's own frames after the recorded video's pixel "
               "format alone (4:2:0 chroma): what a perfect twin reaches at most against this recording.</p>"
               "<div class='grid'>")
    cams = list(v["cameras"])
    se = rep["series"]
    out.append(line_plot([Line(c, se["psnr"][c], COLOURS[i % len(COLOURS)]) for i, c in enumerate(cams)],
                         "PSNR per frame (dB)"))
    out.append(line_plot([Line(c, se["ssim"][c], COLOURS[i % len(COLOURS)]) for i, c in enumerate(cams)],
                         "SSIM per frame"))
    out.append("</div>")
    if r is not None and r.frames is not None:
        out.append(f"<h3>Worst frames: recorded | twin | |difference| x{DIFF_GAIN}</h3>")
        for cam in cams:
            for neg_psnr, t, rec_img, twin_img in r.frames.ranked(cam):
                strip = np.concatenate([rec_img, twin_img, difference(rec_img, twin_img)], axis=1)
                scale = max(1, min(4, 480 // max(strip.shape[1] // 3, 1) // 2))
                out.append(f"<figure><img src='{_png(strip, scale)}' alt='{_e(cam)} step {t}'><figcaption>{_e(cam)} "
                           f"step {t}: PSNR {-neg_psnr:.2f} dB, SSIM {se['ssim'][cam][t]:.4f}</figcaption></figure>")
    return out


def render(rep: dict[str, Any], r: Replayed | None = None) -> str:
    tw = rep["twin"]
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>replay "
           f"{_e(rep['episode'])}</title><style>{STYLE}</style></head><body>",
           f"<h1>Replay of {_e(rep['episode'])}</h1>",
           f"<p>{_e(rep['jsonl'])}: {rep['steps']} steps at {rep['fps']:g} Hz, <b>{_e(rep['mode'])}</b> mode. Twin: "
           f"{_e(tw['robot'])} in {_e(tw['scene'])}, {_e(tw['controller'])} controller, task "
           f"{_e(tw['task'] or 'none')}, seed {_e(tw['seed'])}, calibration {_e(tw['calibration'] or 'the scene’s')}"
           f", render mode {_e(tw['render_mode'] or 'the scene’s')}.</p>",
           _verdict(rep)]
    out += [f"<p>note: {_e(n)}</p>" for n in rep["notes"]]
    out += _motion(rep)
    out += _visual(rep, r)
    t = rep["timing"]
    step = "" if t["step_realtime_factor"] is None else f", stepping alone {t['step_realtime_factor']:.2f}x"
    out.append(f"<h2>Time</h2><p>{t['wall_s']:.2f} s for {t['episode_s']:.2f} s of recording: "
               f"{t['realtime_factor']:.2f}x real time{step} (stepping {t['step_s']:.2f} s, rendering "
               f"{t['render_s']:.2f} s, comparing {t['compare_s']:.2f} s, writing {t['sinks_s']:.2f} s).</p>")
    th = rep["thresholds"]
    out.append(f"<p>Thresholds: joints {th['joint_rad']:g} rad, tool {th['ee_pos_mm']:g} mm and "
               f"{th['ee_rot_deg']:g} deg, gripper {th['gripper']:g}, objects {th['object_mm']:g} mm. Everything on "
               f"this page is in report.json.</p></body></html>")
    return "\n".join(out)


def write_html(path: Path, rep: dict[str, Any], r: Replayed | None = None) -> Path:
    path = Path(path)
    path.write_text(render(rep, r), encoding="utf-8")
    return path


def render_index(summary: dict[str, Any]) -> str:
    """The page linking each episode's report, with the summary table's rows."""
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>replay "
           f"{_e(summary['dataset'])}</title><style>{STYLE}</style></head><body>",
           f"<h1>Replay of {_e(summary['dataset'])}</h1><p>{len(summary['episodes'])} episodes, "
           f"{summary['mode']} mode, {len(summary['failed'])} not replayed.</p><table><tr>"]
    cols = summary["columns"]
    out.append("".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>")
    for row in summary["episodes"]:
        link = f"<a href='{_e(row['report_html'])}'>{_e(row['episode'])}</a>" if row.get("report_html") else \
            _e(row["episode"])
        out.append("<tr><td>" + link + "</td>" + "".join(f"<td>{_e(row['cells'][c])}</td>" for c in cols[1:])
                   + "</tr>")
    out.append("</table>")
    for f in summary["failed"]:
        out.append(f"<p class='bad'>{_e(f['episode'])}: {_e(f['error'])}</p>")
    out.append("</body></html>")
    return "\n".join(out)
