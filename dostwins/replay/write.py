"""One episode replayed into an output folder: ``report.json``, ``report.html``, ``replay.mp4`` and, when asked
for, a rerun recording. The twin is built and checked against the episode before the folder is made."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..folders import output_folder
from .episode import load_episode
from .report import REPORT_JSON, build_report, write_json
from .run import Sink, run
from .options import ReplayOptions
from .setup import build_twin
from .video import VIDEO_FILE, ReplayVideo

if TYPE_CHECKING:
    from dexvla.data.reader import DexdataReader

REPORT_HTML = "report.html"


def replay_episode(jsonl: str | Path, out: str | Path, opts: ReplayOptions | None = None, progress: bool = False,
                   reader: DexdataReader | None = None) -> dict[str, Any]:
    """Replay the episode at ``jsonl`` into the folder ``out``; returns the report (also ``out/report.json``).
    ``progress``: a bar over the steps (a line every ~10 s off a terminal)."""
    opts = opts or ReplayOptions()
    out = Path(out)
    rec = load_episode(jsonl, reader)
    twin = build_twin(rec, opts)  # every mismatch is an error here, before anything is written
    video = opts.render and opts.video
    outputs: dict[str, str | None] = {"report_json": str(out / REPORT_JSON),
                                      "report_html": str(out / REPORT_HTML) if opts.html else None,
                                      "video": str(out / VIDEO_FILE) if video else None,
                                      "rrd": str(opts.rrd) if opts.rrd else None}
    sinks: list[Sink] = []
    try:
        with output_folder(out):
            if video:
                sinks.append(ReplayVideo(out / VIDEO_FILE, {c.name: c.size for c in rec.meta.cameras},
                                         float(rec.meta.fps)))
            if opts.rrd:
                from .rrd_sink import ReplayRrd

                sinks.append(ReplayRrd(Path(opts.rrd), rec, twin))
            replayed = run(rec, twin, opts, sinks, progress)
            for s in sinks:
                finish = getattr(s, "finish", None)
                if finish is not None:
                    finish(replayed)
    finally:
        for s in sinks:
            s.close()
        twin.env.close()
    report = build_report(replayed, opts, outputs)
    write_json(out, report)
    if opts.html:
        from .html import write_html

        write_html(out / REPORT_HTML, report, replayed)
    return report
