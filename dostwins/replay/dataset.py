"""Replaying every episode of a dataset: each into ``OUT/<episode>/`` (its report, video, recording), in worker
processes when asked, with one summary: ``OUT/summary.json``, ``OUT/index.html`` and the table the command prints.

An episode that cannot be replayed (a mismatch with the twin, a broken file) is listed with its one-line reason
and the others go on; the caller decides what that means (the command exits 4). Workers are spawned (no inherited
GL or FFmpeg state) and exit when this process dies (:func:`dostwins.tied.exit_with_parent`).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

from dexvla.data.errors import DexdataError
from dexvla.data.fsio import write_json_atomic
from dexvla.progress import Progress

from ..assets import AssetError
from ..tied import exit_with_parent
from .episode import episode_files, locate
from .options import ReplayOptions

SUMMARY_JSON = "summary.json"
INDEX_HTML = "index.html"
COLUMNS = ("episode", "steps", "sim", "joint rmse (rad)", "tool rmse (mm)", "tool max (mm)", "first over",
           "PSNR (dB)", "SSIM", "success rec/replay", "x real time")


def _yn(v: bool | None) -> str:
    return {True: "yes", False: "no", None: "-"}[v]


def row(rep: dict[str, Any], out: Path) -> dict[str, Any]:
    """An episode's line of the summary, from its report."""
    m, s, v, sc = rep["motion"], rep["sim"], rep["visual"], rep["success"]
    ee = m["ee"]
    fe = m["first_exceed"]
    cells = {
        "steps": rep["steps"],
        "sim": "-" if s is None else ("exact" if s["bit_exact"] else f"from {s['first_mismatch']}"),
        "joint rmse (rad)": "-" if m["joints"] is None else f"{m['joints']['rmse']:.3g}",
        "tool rmse (mm)": f"{max(e['pos_mm']['rmse'] for e in ee):.3g}",
        "tool max (mm)": f"{max(e['pos_mm']['max'] for e in ee):.3g}",
        "first over": "-" if fe is None else str(fe["step"]),
        "PSNR (dB)": "-" if v is None else f"{v['psnr_mean']:.2f}",
        "SSIM": "-" if v is None else f"{v['ssim_mean']:.4f}",
        "success rec/replay": f"{_yn(sc['recorded'])}/{_yn(sc['replay'])}",
        "x real time": f"{rep['timing']['realtime_factor']:.2f}",
    }
    html = rep["outputs"].get("report_html")
    return {"episode": rep["episode"], "cells": cells,
            "report_json": os.path.relpath(rep["outputs"]["report_json"], out),
            "report_html": os.path.relpath(html, out) if html else None,
            "bit_exact": None if s is None else s["bit_exact"],
            "first_exceed": fe, "psnr_mean": None if v is None else v["psnr_mean"],
            "ssim_mean": None if v is None else v["ssim_mean"], "success": sc,
            "realtime_factor": rep["timing"]["realtime_factor"]}


def replay_one(jsonl: str, out: str, opts: ReplayOptions) -> dict[str, Any]:
    """One episode of a dataset (in a worker or not): its summary row, or {episode, error}."""
    from .write import replay_episode

    name = locate(Path(jsonl))[1]
    try:
        rep = replay_episode(jsonl, Path(out) / name, opts)
        return row(rep, Path(out))
    except (DexdataError, AssetError, ValueError, FileNotFoundError, KeyError) as e:  # bad input: its one line
        return {"episode": name, "error": str(e.args[0] if isinstance(e, KeyError) and e.args else e)}
    except Exception as e:  # noqa: BLE001 - an episode that cannot be replayed is reported; the others go on
        return {"episode": name, "error": f"unexpected {type(e).__name__}: {e} (a bug: please report it)"}


def _results(files: list[Path], out: Path, opts: ReplayOptions, rrd: bool, workers: int
             ) -> Iterator[dict[str, Any]]:
    def opts_for(f: Path) -> ReplayOptions:
        return replace(opts, rrd=out / locate(f)[1] / "replay.rrd") if rrd else opts

    if workers <= 1 or len(files) <= 1:
        for f in files:
            yield replay_one(str(f), str(out), opts_for(f))
        return
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(replay_one, str(f), str(out), opts_for(f)): f for f in files}
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except BrokenProcessPool:
                yield {"episode": locate(futures[fut])[1], "error": "the worker process died"}


def replay_dataset(root: str | Path, out: str | Path, opts: ReplayOptions | None = None, workers: int = 1,
                   rrd: bool = False, progress: bool = True) -> dict[str, Any]:
    """Replay every episode of the dataset at ``root`` into ``out``; ``rrd``: a rerun recording per episode.
    Returns the summary (also ``out/summary.json`` and ``out/index.html``)."""
    from .html import render_index

    opts = replace(opts or ReplayOptions(), rrd=None)
    root, out = Path(root), Path(out)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    files = episode_files(root)
    if not files:
        raise ValueError(f"{root}: no episodes under jsonl/")
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    with Progress(f"replay {root.name}", len(files), enabled=progress) as bar:
        for res in _results(files, out, opts, rrd, workers):
            rows[res["episode"]] = res
            bad = sum("error" in r for r in rows.values())
            bar.update(1, f"{len(rows) - bad} replayed, {bad} failed")
    order = [locate(f)[1] for f in files]
    done = [rows[n] for n in order if "error" not in rows[n]]
    failed = [rows[n] for n in order if "error" in rows[n]]
    summary = {"dataset": str(root), "mode": opts.mode, "columns": list(COLUMNS), "episodes": done, "failed": failed,
               "overall": _overall(done), "seconds": time.perf_counter() - t0}
    write_json_atomic(out / SUMMARY_JSON, summary)
    (out / INDEX_HTML).write_text(render_index(summary), encoding="utf-8")
    return summary


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return sum(v) / len(v) if v else None


def _overall(rows: list[dict[str, Any]]) -> dict[str, Any]:
    sims = [r["bit_exact"] for r in rows if r["bit_exact"] is not None]
    judged = [r["success"] for r in rows if r["success"]["replay"] is not None and r["success"]["recorded"] is not None]
    return {"episodes": len(rows), "bit_exact": sum(sims) if sims else None, "with_sim": len(sims),
            "diverged": sum(r["first_exceed"] is not None for r in rows),
            "psnr_mean": _mean([r["psnr_mean"] for r in rows]), "ssim_mean": _mean([r["ssim_mean"] for r in rows]),
            "success_agrees": sum(s["replay"] == s["recorded"] for s in judged), "success_judged": len(judged),
            "realtime_factor": _mean([r["realtime_factor"] for r in rows])}


def summary_table(summary: dict[str, Any]) -> str:
    """The summary as a plain-text table (one row per episode, then the totals and the failures)."""
    cols = summary["columns"]
    rows = [[r["episode"]] + [str(r["cells"][c]) for c in cols[1:]] for r in summary["episodes"]]
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cols, widths)))]
    lines += ["  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths))) for r in rows]
    o = summary["overall"]
    tail = [f"{o['episodes']} replayed ({summary['mode']} mode)"]
    if o["with_sim"]:
        tail.append(f"{o['bit_exact']}/{o['with_sim']} bit-exact")
    tail.append(f"{o['diverged']} over a threshold")
    if o["psnr_mean"] is not None:
        tail.append(f"PSNR {o['psnr_mean']:.2f} dB, SSIM {o['ssim_mean']:.4f}")
    if o["success_judged"]:
        tail.append(f"success as recorded in {o['success_agrees']}/{o['success_judged']}")
    lines.append("; ".join(tail))
    lines += [f"not replayed: {f['episode']}: {f['error']}" for f in summary["failed"]]
    return "\n".join(lines)
