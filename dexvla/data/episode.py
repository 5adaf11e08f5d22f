"""One episode's jsonl file, parsed once into arrays: states, actions, prompts and media references.

This is the only place that reads jsonl lines; the reader (which raises on the first problem) and the
validator (which collects them all) share it, so both hold every line to the same rules:

- a line is a JSON object; ``images_N`` / ``depths_N`` entries are ``{"type": "video", "url", "frame_idx"}``
  or ``{"type": "image", "url"}`` with the url inside the dataset; ``prompt`` is a string; ``is_robot``
  (default true) a boolean; robot lines carry ``state``, a list of finite numbers;
- dims, media keys and the presence of ``action`` are the same on every line of an episode.

Actions: a stored ``action`` wins; an episode without one gets ``action[t] = state[t+1]``, and its last
frame holds still (``action[N-1] = state[N-1]``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DexdataError
from .paths import url_problem

RESERVED_KEYS = ("state", "action", "prompt", "is_robot")
MEDIA_PREFIXES = ("images_", "depths_")
MEDIA_TYPES = ("video", "image")
_F32_MAX = float(np.finfo(np.float32).max)


def is_media_key(key: str) -> bool:
    return key.startswith(MEDIA_PREFIXES)


@dataclass(frozen=True)
class Problem:
    path: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.message}"


@dataclass
class MediaColumn:
    """The references of one media key across an episode."""

    kind: str  # "video" or "image"
    urls: list[str]  # distinct urls, in first-use order
    url_index: np.ndarray  # int32[N]: which url each frame uses
    frame_idx: np.ndarray  # int64[N]: frame inside the video (-1 for images)


@dataclass
class EpisodeTable:
    name: str
    path: Path
    state: np.ndarray  # float32[N, Ds] (N x 0 when no line carries a state)
    action: np.ndarray  # float32[N, Da]
    action_stored: bool
    prompts: list[str]
    is_robot: np.ndarray  # bool[N]
    media: dict[str, MediaColumn]
    line_offsets: np.ndarray  # int64[N + 1]: byte offset of each line, then the file size

    def __len__(self) -> int:
        return len(self.prompts)

    def line(self, t: int) -> dict[str, Any]:
        """The full jsonl line of frame ``t`` (extra keys included), read from disk by offset."""
        with open(self.path, "rb") as f:
            f.seek(int(self.line_offsets[t]))
            return json.loads(f.read(int(self.line_offsets[t + 1] - self.line_offsets[t])))


@dataclass
class ParsedEpisode:
    table: EpisodeTable | None  # None when any problem was found
    problems: list[Problem] = field(default_factory=list)
    # (line number, media key, kind, url, frame_idx) for each well-formed media entry
    refs: list[tuple[int, str, str, str, int]] = field(default_factory=list)


def _numbers(v: Any) -> str | None:
    if not isinstance(v, list):
        return f"must be a list of numbers, got {type(v).__name__}"
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            return f"must be a list of numbers, holds {str(x)[:40]!r}"
        if isinstance(x, float) and not math.isfinite(x):
            return f"holds a non-finite value ({x})"
        if abs(x) > _F32_MAX:
            return f"holds a number beyond float32 range ({str(x)[:20]})"
    return None


def parse_episode(root: Path, path: Path, name: str, collect: bool = False, report_as: str | None = None,
                  max_problems: int = 50) -> ParsedEpisode:
    """Parse one episode file. Raises DexdataError at the first problem unless ``collect``."""
    where = report_as or str(path)
    out = ParsedEpisode(table=None)

    def problem(line: int, message: str) -> None:
        if not collect:
            raise DexdataError(where, message, line)
        if len(out.problems) < max_problems:
            out.problems.append(Problem(where, line, message))

    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        problem(0, f"cannot read: {e.strerror or e}")
        return out
    states: list[list[float]] = []
    actions: list[list[float]] = []
    prompts: list[str] = []
    robots: list[bool] = []
    offsets: list[int] = []
    media: dict[str, dict[str, Any]] = {}
    first: dict[str, Any] = {}  # what the first good line fixed: dims, media keys, action presence
    url_ok: dict[str, str | None] = {}
    pos = 0
    lineno = 0
    for line_bytes in raw.split(b"\n"):  # "\n" only, as index.count_lines counts them
        lineno += 1
        start = pos
        pos += len(line_bytes) + 1
        if not line_bytes.strip():
            continue
        try:
            rec = json.loads(line_bytes)
        except UnicodeDecodeError:
            problem(lineno, "not UTF-8 text")
            continue
        except json.JSONDecodeError as e:
            problem(lineno, f"invalid JSON: {e.msg.removesuffix(' at')} (column {e.colno})")
            continue
        except RecursionError:
            problem(lineno, "invalid JSON: nested too deeply")
            continue
        if not isinstance(rec, dict):
            problem(lineno, f"a line must be a JSON object, got {type(rec).__name__}")
            continue
        bad = False
        is_robot = rec.get("is_robot", True)
        if not isinstance(is_robot, bool):
            problem(lineno, f"is_robot must be true or false, got {is_robot!r}")
            bad = True
        prompt = rec.get("prompt")
        if not isinstance(prompt, str):
            problem(lineno, "missing 'prompt'" if prompt is None else f"prompt must be a string, got {prompt!r}")
            bad = True
        state = rec.get("state")
        if state is None:
            if is_robot is True:
                problem(lineno, "missing 'state' (required on robot lines)")
                bad = True
            state = []
        elif (msg := _numbers(state)) is not None:
            problem(lineno, f"state {msg}")
            bad = True
        action = rec.get("action")
        if action is not None and (msg := _numbers(action)) is not None:
            problem(lineno, f"action {msg}")
            bad = True
        keys = sorted(k for k in rec if is_media_key(k))
        entries = {}
        for key in keys:
            ent = rec[key]
            if not isinstance(ent, dict):
                problem(lineno, f"{key} must be an object with type and url, got {type(ent).__name__}")
                bad = True
                continue
            kind, url = ent.get("type"), ent.get("url")
            if kind not in MEDIA_TYPES:
                problem(lineno, f"{key}.type must be 'video' or 'image', got {kind!r}")
                bad = True
                continue
            if isinstance(url, str) and url in url_ok:
                msg = url_ok[url]
            else:
                msg = url_problem(root, url)
                if isinstance(url, str):
                    url_ok[url] = msg
            if msg:
                problem(lineno, f"{key}: {msg}")
                bad = True
                continue
            fidx = ent.get("frame_idx") if kind == "video" else -1  # a still image has no frame index
            if kind == "video" and (isinstance(fidx, bool) or not isinstance(fidx, int) or not 0 <= fidx < 2**62):
                problem(lineno, f"{key}.frame_idx must be a non-negative integer, got {str(fidx)[:40]}")
                bad = True
                continue
            entries[key] = (kind, url, fidx)
            out.refs.append((lineno, key, kind, url, fidx))
        if bad:
            continue
        sig = {"state_dim": len(state), "action": action is not None, "media": keys,
               "action_dim": len(action) if action is not None else None}
        if not first:
            first.update(sig, line=lineno)
        else:
            if sig["state_dim"] != first["state_dim"]:
                problem(lineno, f"state has {sig['state_dim']} values, line {first['line']} has {first['state_dim']}")
                continue
            if sig["action"] != first["action"]:
                has = "has" if sig["action"] else "lacks"
                problem(lineno, f"{has} 'action' unlike line {first['line']}: all lines of an episode must agree")
                continue
            if sig["action_dim"] != first["action_dim"]:
                problem(lineno, f"action has {sig['action_dim']} values, line {first['line']} has "
                                f"{first['action_dim']}")
                continue
            if sig["media"] != first["media"]:
                problem(lineno, f"media keys {sig['media']} differ from line {first['line']}'s {first['media']}")
                continue
        states.append(state)
        if action is not None:
            actions.append(action)
        prompts.append(prompt)
        robots.append(is_robot)
        offsets.append(start)
        for key, (kind, url, fidx) in entries.items():
            col = media.setdefault(key, {"kind": kind, "urls": {}, "url_index": [], "frame_idx": []})
            if col["kind"] != kind:
                problem(lineno, f"{key}.type is {kind!r}, earlier lines use {col['kind']!r}")
                continue
            col["url_index"].append(col["urls"].setdefault(url, len(col["urls"])))
            col["frame_idx"].append(fidx)
    if not prompts and not out.problems:
        problem(0, "empty episode: no lines")
    if out.problems or not prompts:
        return out

    state_arr = np.asarray(states, dtype=np.float32).reshape(len(prompts), -1)
    if first["action"]:
        action_arr = np.asarray(actions, dtype=np.float32)
    else:
        if state_arr.shape[1] == 0:
            problem(first["line"], "no 'action' and no 'state' to derive actions from")
            return out
        action_arr = np.concatenate([state_arr[1:], state_arr[-1:]], axis=0)
    cols = {
        key: MediaColumn(c["kind"], list(c["urls"]), np.asarray(c["url_index"], dtype=np.int32),
                         np.asarray(c["frame_idx"], dtype=np.int64))
        for key, c in media.items()
    }
    out.table = EpisodeTable(
        name=name, path=Path(path), state=state_arr, action=action_arr, action_stored=first["action"],
        prompts=prompts, is_robot=np.asarray(robots, dtype=bool), media=cols,
        line_offsets=np.asarray(offsets + [len(raw)], dtype=np.int64))
    return out


def load_episode(root: Path, path: Path, name: str) -> EpisodeTable:
    table = parse_episode(root, path, name).table
    assert table is not None  # parse_episode raised otherwise
    return table
