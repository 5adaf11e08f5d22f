"""``summary.html`` of ``dostwins twin check``: one self-contained page (camera images embedded as PNGs, no scripts,
no network): the verdict, errors, warnings with their fixes, the parts and where they come from, every camera's
render, the joint sweeps and a map of the table top the tool reaches."""

from __future__ import annotations

from pathlib import Path

from ..replay.html import STYLE, _e, _png
from .check import CheckReport


def _reach_map(rep: CheckReport) -> list[str]:
    r = rep.reach
    if r is None:
        return []
    nx, ny = r.grid
    ok = r.reached.reshape(nx, ny)
    err = r.error.reshape(nx, ny)
    pts = r.points.reshape(nx, ny, 3)
    rows = ["<table><tr><th>x \\ y (m)</th>" + "".join(f"<th>{pts[0, j, 1]:+.2f}</th>" for j in range(ny)) + "</tr>"]
    for i in range(nx - 1, -1, -1):  # far side of the table first
        cells = ["<td class='ok'>reached</td>" if ok[i, j] else f"<td class='bad'>{err[i, j] * 100:.0f} cm off</td>"
                 for j in range(ny)]
        rows.append(f"<tr><th>{pts[i, 0, 0]:+.2f}</th>" + "".join(cells) + "</tr>")
    rows.append("</table>")
    return rows


def render(rep: CheckReport) -> str:
    verdict = ("<p class='ok'><b>usable</b>: it builds and renders" + (f", with {len(rep.warnings)} warnings"
                                                                        if rep.warnings else "") + "</p>"
               if rep.usable else f"<p class='bad'><b>unusable</b>: {len(rep.errors)} errors</p>")
    out = ["<!doctype html><html><head><meta charset='utf-8'>", f"<title>twin check {_e(rep.name or rep.path)}</title>",
           f"<style>{STYLE}</style></head><body>", f"<h1>twin check: {_e(rep.name or rep.path)}</h1>",
           f"<p>{_e(rep.path)}; robot {_e(rep.robot or '-')}</p>", verdict]
    if rep.errors:
        out += ["<h2>Errors</h2><ul>"] + [f"<li class='bad'>{_e(e)}</li>" for e in rep.errors] + ["</ul>"]
    if rep.warnings:
        out += ["<h2>Missing and warnings</h2><ul>"]
        out += [f"<li>{_e(w.what)}<br><small>fix: <code>{_e(w.fix)}</code></small></li>" for w in rep.warnings]
        out.append("</ul>")
    if rep.parts:
        out += ["<h2>Parts</h2><table><tr><th>part</th><th>from</th></tr>"]
        out += [f"<tr><td>{_e(p)}</td><td style='text-align:left'>{_e(s)}</td></tr>" for p, s in rep.parts]
        out.append("</table>")
    if rep.cameras:
        out += ["<h2>Cameras</h2><div class='grid'>"]
        for c in rep.cameras:
            scale = 2 if c.image is not None and c.image.shape[1] <= 160 else 1
            img = f"<img alt='{_e(c.view)}' src='{_png(c.image, scale)}'>" if c.image is not None else ""
            out.append(f"<figure>{img}<figcaption>{_e(c.view)} ({_e(c.name)}): {_e(c.size)} {_e(c.mode)}, robot on "
                       f"{c.robot_share:.1%}; {_e(c.calibration or 'uncalibrated')}</figcaption></figure>")
        out.append("</div>")
    if rep.sweeps:
        out += ["<h2>Joint sweeps</h2><p>each joint from home to its limits, the others at home</p>",
                "<table><tr><th>joint</th><th>limits (rad)</th><th>free (rad)</th><th>first contact</th></tr>"]
        for w in rep.sweeps:
            out.append(f"<tr><td>{_e(w.joint)}</td><td>{w.limits[0]:+.2f} .. {w.limits[1]:+.2f}</td>"
                       f"<td class='{'ok' if w.whole else ''}'>{w.free[0]:+.2f} .. {w.free[1]:+.2f}</td>"
                       f"<td style='text-align:left'>{_e('; '.join(w.hits) or 'none')}</td></tr>")
        out.append("</table>")
    if rep.reach is not None:
        out += [f"<h2>Reach</h2><p>{int(rep.reach.reached.sum())} of {len(rep.reach.reached)} points of the table top "
                f"(the tool as at home, 5 cm above the table, within 1 cm)" + (
                    "; objects: " + ", ".join(f"{_e(k)} {'reachable' if v else 'out of reach'}"
                                              for k, v in rep.reach.objects.items()) if rep.reach.objects else "")
                + "</p>"] + _reach_map(rep)
    out.append("</body></html>")
    return "\n".join(out)


def write_summary(path: Path, rep: CheckReport) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(rep))
    return path
