"""``dexvla data info``: what a dataset holds, at a glance."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .reader import DexdataReader


def disk_usage(root: Path) -> dict[str, int]:
    """Bytes on disk by top-level part (video, jsonl, other)."""
    out = {"video": 0, "jsonl": 0, "other": 0}
    for dirpath, _dirs, files in os.walk(root):
        part = Path(dirpath).relative_to(root).parts
        bucket = part[0] if part and part[0] in out else "other"
        for fn in files:
            try:
                out[bucket] += os.lstat(os.path.join(dirpath, fn)).st_size
            except FileNotFoundError:
                pass
    return out


def dataset_info(root: str | Path) -> dict[str, Any]:
    reader = DexdataReader(root, write_cache=False)
    m = reader.meta
    frames = [e.frames for e in reader.episodes]
    sources = {}
    for name in (e.name for e in reader.episodes):
        src = m.episodes.get(name, {}).get("action_source")
        sources[src or "unknown"] = sources.get(src or "unknown", 0) + 1
    return {
        "root": str(reader.root),
        "episodes": reader.num_episodes,
        "frames": len(reader),
        "frames_per_episode": {"min": min(frames, default=0), "max": max(frames, default=0),
                               "mean": (sum(frames) / len(frames)) if frames else 0.0},
        "fps": m.fps,
        "fps_known": not m.inferred,
        "duration_s": len(reader) / m.fps,
        "robot": m.robot,
        "cameras": [{"name": c.name, "key": c.key, "resolution": f"{c.width}x{c.height}", "depth": c.depth}
                    for c in m.cameras],
        "state_dim": m.state_dim,
        "action_dim": m.action_dim,
        "state_names": m.state_names,
        "action_names": m.action_names,
        "non_delta_dims": m.non_delta_dims,
        "periodic_dims": m.periodic_dims,
        "action_meaning": m.action_meaning,
        "action_source": sources,
        "video": {"codec": m.video.codec, "crf": m.video.crf, "gop": m.video.gop},
        "bytes": disk_usage(reader.root),
    }


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def format_info(info: dict[str, Any]) -> str:
    fpe = info["frames_per_episode"]
    dur = info["duration_s"]
    lines = [
        f"dataset     {info['root']}",
        f"episodes    {info['episodes']}  (frames per episode: min {fpe['min']}, mean {fpe['mean']:.1f}, "
        f"max {fpe['max']})",
        f"frames      {info['frames']}",
        f"fps         {info['fps']:g}"
        + ("" if info["fps_known"] else "  (assumed: no meta.json; `dexvla data init` writes one)"),
        f"duration    {dur / 60:.1f} min ({dur:.1f} s)",
        f"robot       {info['robot'] or '-'}",
        f"state       {info['state_dim']} dims" + (f": {', '.join(info['state_names'])}" if info["state_names"]
                                                    else ""),
        f"action      {info['action_dim']} dims" + (f": {', '.join(info['action_names'])}" if info["action_names"]
                                                     else ""),
        f"non-delta   {info['non_delta_dims'] or '-'}   periodic {info['periodic_dims'] or '-'}",
        f"meaning     {info['action_meaning']} actions",
        "actions     " + ", ".join(f"{k}: {v} episodes" for k, v in sorted(info["action_source"].items())),
        f"video       {info['video']['codec']} crf {info['video']['crf']} gop {info['video']['gop']}",
        "cameras",
    ]
    for c in info["cameras"]:
        lines.append(f"  {c['key']:<10} {c['name']:<16} {c['resolution']:>9}" + ("  + depth" if c["depth"] else ""))
    b = info["bytes"]
    lines.append(f"size        {_size(sum(b.values()))}  (video {_size(b['video'])}, jsonl {_size(b['jsonl'])}, "
                 f"other {_size(b['other'])})")
    return "\n".join(lines)
