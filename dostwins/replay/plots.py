"""Line plots as inline SVG (no scripts, no network): what ``report.html`` draws traces and errors with."""

from __future__ import annotations

import html
import math
from dataclasses import dataclass

import numpy as np

COLOURS = ("#4c78a8", "#f58518", "#54a24b", "#e45756", "#72b7b2", "#b279a2", "#ff9da6", "#9d755d", "#bab0ac")


@dataclass
class Line:
    label: str
    values: list[float] | np.ndarray
    colour: str = COLOURS[0]
    dashed: bool = False


def _ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    if hi <= lo:
        return [lo]
    step = 10 ** math.floor(math.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= n:
            step *= m
            break
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step) + 1)]


def line_plot(lines: list[Line], title: str, width: int = 460, height: int = 170, hline: float | None = None,
              mark_x: int | None = None, ylabel: str = "") -> str:
    """An SVG plot of ``lines`` against step; ``hline`` draws a threshold, ``mark_x`` a vertical marker."""
    left, right, bottom = 52, 10, 24
    legend, x, y = [], left, 28  # entries wrap onto rows under the title
    for ln in lines:
        w = 24 + 6 * len(ln.label)
        if x + w > width and x > left:
            x, y = left, y + 13
        legend.append((ln, x, y))
        x += w
    top = y + 8
    height += y - 28
    pw, ph = width - left - right, height - top - bottom
    ys = [np.asarray(ln.values, dtype=np.float64) for ln in lines]
    finite = np.concatenate([y[np.isfinite(y)] for y in ys] + [np.asarray([hline] if hline is not None else [])])
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-9), hi + 0.5 * max(abs(hi), 1e-9)
    n = max((len(y) for y in ys), default=1)

    def px(i: float) -> float:
        return left + pw * (i / max(n - 1, 1))

    def py(v: float) -> float:
        return top + ph * (1 - (v - lo) / (hi - lo))

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
           f'aria-label="{html.escape(title)}" font-family="sans-serif">'
           f'<rect width="{width}" height="{height}" fill="#fff"/>'
           f'<text x="{left}" y="13" font-size="12">{html.escape(title)}</text>',
           f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#ccc"/>']
    for v in _ticks(lo, hi):
        out.append(f'<line x1="{left}" y1="{py(v):.1f}" x2="{left + pw}" y2="{py(v):.1f}" stroke="#eee"/>'
                   f'<text x="{left - 4}" y="{py(v) + 4:.1f}" font-size="10" text-anchor="end">{v:.3g}</text>')
    for v in _ticks(0, n - 1):
        out.append(f'<text x="{px(v):.1f}" y="{height - 8}" font-size="10" text-anchor="middle">{v:.0f}</text>')
    if ylabel:
        out.append(f'<text x="10" y="{top + ph / 2:.0f}" font-size="10" transform="rotate(-90 10 {top + ph / 2:.0f})" '
                   f'text-anchor="middle">{html.escape(ylabel)}</text>')
    if hline is not None:
        out.append(f'<line x1="{left}" y1="{py(hline):.1f}" x2="{left + pw}" y2="{py(hline):.1f}" stroke="#e45756" '
                   f'stroke-dasharray="2,3"/>')
    if mark_x is not None:
        out.append(f'<line x1="{px(mark_x):.1f}" y1="{top}" x2="{px(mark_x):.1f}" y2="{top + ph}" stroke="#e45756"/>')
    for ln, y in zip(lines, ys, strict=True):
        pts = " ".join(f"{px(i):.1f},{py(v):.1f}" for i, v in enumerate(y) if np.isfinite(v))
        dash = ' stroke-dasharray="5,3"' if ln.dashed else ""
        out.append(f'<polyline points="{pts}" fill="none" stroke="{ln.colour}" stroke-width="1.4"{dash}>'
                   f'<title>{html.escape(ln.label)}</title></polyline>')
    for ln, x, y in legend:
        dash = ' stroke-dasharray="4,2"' if ln.dashed else ""
        out.append(f'<line x1="{x}" y1="{y - 4}" x2="{x + 16}" y2="{y - 4}" stroke="{ln.colour}" stroke-width="2"'
                   f'{dash}/><text x="{x + 19}" y="{y}" font-size="10">{html.escape(ln.label)}</text>')
    out.append(f'<text x="{left - 14}" y="{height - 8}" font-size="10" text-anchor="end">step</text>')
    out.append("</svg>")
    return "".join(out)
