"""What the viewer plays back, one episode at a time (:class:`Source`), and the episode lists of datasets,
evaluations and replays of datasets (:class:`EpisodeRow`, :func:`episode_rows`).

- a Dexdata episode (:class:`RecordedSource`): the twin the replay builds for it (:func:`dostwins.replay.setup.
  build_twin`), put at each recorded state (:class:`dostwins.replay.run.Placer`: the ``sim`` key, else joints,
  else IK from tool poses); the recorded frames; state and action plots.
- a replay folder (:class:`ReplaySource`): its episode as above, ``replay.mp4`` (recorded | twin | difference)
  as the recorded frames, and the report's error traces (joints, tool position and orientation, gripper, PSNR).
- an evaluation episode (:class:`EvalSource`): evaluations record no states, so the twin shows the episode's
  reset (task, scene and seed as recorded), beside the episode's video, frame by frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .plots import named_columns

if TYPE_CHECKING:
    from ..env import TwinEnv


class Source:
    """One episode to play: ``steps`` frames at ``fps``; :meth:`put` poses ``env`` at a step (worker thread)."""

    title: str = ""
    env: TwinEnv
    steps: int = 0
    fps: float = 10.0
    plots: dict[str, dict[str, np.ndarray]]
    info: str = ""  # a line on the episode (seed, success, reason)

    def put(self, t: int) -> None:
        raise NotImplementedError

    def recorded(self, t: int) -> dict[str, np.ndarray]:
        """Recorded frames at step ``t`` by label ({} when none)."""
        return {}

    def close(self) -> None:
        self.env.close()


class RecordedSource(Source):
    def __init__(self, jsonl: str | Path, frames: bool = True):
        from ..replay.episode import load_episode
        from ..replay.options import ReplayOptions
        from ..replay.run import Placer, recorded_motion
        from ..replay.setup import build_twin

        self.rec = load_episode(jsonl)
        self.twin = build_twin(self.rec, ReplayOptions(render=True, video=False, html=False))
        self.env = self.twin.env
        self.env.reset(self.twin.seed if self.twin.seed is not None else 0)
        self.placer = Placer(self.rec, self.twin, recorded_motion(self.rec, self.twin))
        self.steps, self.fps = self.rec.steps, float(self.rec.meta.fps)
        self.title = f"{self.rec.root.name}/{self.rec.name}"
        meta = self.rec.meta
        self.plots = {"state": named_columns(self.rec.state, meta.state_names, "s")}
        if len(self.rec.action):
            self.plots["action"] = named_columns(self.rec.action, meta.action_names, "a")
        self._frames = frames
        r = self.rec.record
        self.info = ", ".join(f"{k} {r[k]}" for k in ("task", "seed", "controller") if k in r)

    def put(self, t: int) -> None:
        self.placer.put(int(t))

    def recorded(self, t: int) -> dict[str, np.ndarray]:
        if not self._frames:
            return {}
        out = {}
        for cam in self.rec.meta.cameras:
            if cam.name in self.env.views:
                out[cam.name] = self.rec.reader.frames(self.rec.index, cam.key, [int(t)])[0]
        return out

    def close(self) -> None:
        self.rec.reader.close()
        self.env.close()


class _Video:
    """Frames of one mp4, decoded on demand."""

    def __init__(self, path: Path):
        from dexvla.data.video import VideoDecoder

        self.decoder = VideoDecoder(path)

    def __len__(self) -> int:
        return len(self.decoder)

    def get(self, t: int) -> np.ndarray:
        return self.decoder.get(min(int(t), len(self.decoder) - 1))

    def close(self) -> None:
        self.decoder.close()


def _series(values: Any, names: list[str] | None, prefix: str) -> dict[str, np.ndarray]:
    if values is None:
        return {}
    a = np.asarray([[np.nan if v is None else v for v in (row if isinstance(row, list) else [row])]
                    for row in values], np.float64)
    return named_columns(a, names, prefix) if a.size else {}


class ReplaySource(RecordedSource):
    def __init__(self, folder: str | Path):
        from ..replay.report import read_json

        folder = Path(folder)
        self.report = read_json(folder / "report.json")
        jsonl = Path(self.report["jsonl"])
        if not jsonl.is_file():
            raise FileNotFoundError(f"{folder / 'report.json'}: jsonl: the replayed episode {jsonl} is gone")
        super().__init__(jsonl, frames=False)
        s = self.report.get("series") or {}
        names = s.get("joint_names")
        arms = self.twin.arms
        plots = {"joint error (rad)": _series(s.get("joint_error"), names, "j"),
                 "tool position error (mm)": _series(s.get("ee_pos_mm"), arms, "arm"),
                 "tool orientation error (deg)": _series(s.get("ee_rot_deg"), arms, "arm"),
                 "gripper error": _series(s.get("gripper_error"), arms, "arm"),
                 "PSNR (dB)": {cam: np.asarray(v, np.float64) for cam, v in (s.get("psnr") or {}).items()}}
        self.plots = {**{k: v for k, v in plots.items() if v}, **self.plots}
        video = (self.report.get("outputs") or {}).get("video")
        path = Path(video) if video else folder / "replay.mp4"
        self.video = _Video(path) if path.is_file() else None
        fe = (self.report.get("motion") or {}).get("first_exceed")
        self.info = f"replay ({self.report.get('mode')}): " + (
            f"first over threshold at step {fe['step']} ({fe['what']})" if fe else "within thresholds")

    def recorded(self, t: int) -> dict[str, np.ndarray]:
        return {"recorded | twin | difference": self.video.get(t)} if self.video is not None else {}

    def close(self) -> None:
        if self.video is not None:
            self.video.close()
        super().close()


class EvalSource(Source):
    def __init__(self, folder: str | Path, record: dict[str, Any]):
        from dexvla.data.imagesize import ImageSize

        from ..env import TwinEnv
        from ..robots.controllers import DEFAULT_CONTROLLER

        folder = Path(folder)
        ev = json.loads((folder / "eval.json").read_text()) if (folder / "eval.json").is_file() else {}
        twin = ev.get("twin") or {}
        size = twin.get("size")
        self.env = TwinEnv(record["task"], robot=record.get("robot"), controller=twin.get("controller") or
                           DEFAULT_CONTROLLER, views=tuple(twin["views"]) if twin.get("views") else None,
                           image_size=ImageSize.from_wh(size) if size else None, scene=record.get("scene") or None,
                           render_mode=twin.get("render_mode"))
        self.env.reset(int(record["seed"]))
        video = record.get("video")
        self.video = _Video(folder / video) if video and (folder / video).is_file() else None
        self.steps = len(self.video) if self.video is not None else max(1, int(record.get("steps") or 1))
        self.fps = float(self.env.task.control_hz)
        self.title = record.get("key", "")
        self.plots = {}
        ok = record.get("success")
        self.info = (f"seed {record['seed']}: " + ("success" if ok else (record.get("failure") or
                     record.get("infra_error") or "failure")) + " (the twin shows the episode's reset; "
                     "evaluations record no states)")

    def put(self, t: int) -> None:
        pass

    def recorded(self, t: int) -> dict[str, np.ndarray]:
        return {"episode video": self.video.get(t)} if self.video is not None else {}

    def close(self) -> None:
        if self.video is not None:
            self.video.close()
        self.env.close()


@dataclass(frozen=True)
class EpisodeRow:
    key: str  # what opens it (an episode file, a record key, a replay folder)
    name: str
    success: bool | None
    reason: str
    seed: int | None
    steps: int

    def label(self) -> str:
        ok = {True: "ok", False: "FAIL", None: "-"}[self.success]
        return f"{self.name}  {ok}  seed {'-' if self.seed is None else self.seed}  {self.steps} steps"


SORT_KEYS = ("name", "success", "seed", "steps", "reason")


def sort_rows(rows: list[EpisodeRow], by: str) -> list[EpisodeRow]:
    """Rows sorted by one of :data:`SORT_KEYS` (failures first for ``success``)."""
    if by not in SORT_KEYS:
        raise ValueError(f"sort by {by!r}: one of {', '.join(SORT_KEYS)}")
    key = {"name": lambda r: r.name, "success": lambda r: ({False: 0, None: 1, True: 2}[r.success], r.name),
           "seed": lambda r: (r.seed is None, r.seed or 0, r.name), "steps": lambda r: (r.steps, r.name),
           "reason": lambda r: (r.reason, r.name)}[by]
    return sorted(rows, key=key)


def episode_rows(kind: str, path: Path) -> list[EpisodeRow]:
    """The episodes of a dataset, an evaluation or a replay of a dataset (``kind``: dataset | eval | replay)."""
    if kind == "dataset":
        from dexvla.data.reader import DexdataReader

        reader = DexdataReader(path, write_cache=False)
        try:
            records = reader.meta.episodes if reader.meta is not None else {}
            return [EpisodeRow(str(e.jsonl), e.name, records.get(e.name, {}).get("success"),
                               records.get(e.name, {}).get("reason", ""), records.get(e.name, {}).get("seed"),
                               e.frames) for e in reader.episodes]
        finally:
            reader.close()
    if kind == "eval":
        from ..eval.results import read_records

        return [EpisodeRow(k, k, r.get("success") if not r.get("infra_error") else None,
                           r.get("failure") or r.get("infra_error") or "", r.get("seed"), int(r.get("steps") or 0))
                for k, r in read_records(path).items()]
    if kind == "replay":
        summary = json.loads((path / "summary.json").read_text())
        rows = []
        for e in summary.get("episodes", []):
            rep = path / e["report_json"]
            fe = e.get("first_exceed")
            rows.append(EpisodeRow(str(rep.parent), e["episode"], (e.get("success") or {}).get("replay"),
                                   f"first over at {fe['step']}: {fe['what']}" if fe else "", None,
                                   int((e.get("cells") or {}).get("steps") or 0)))
        return rows
    raise ValueError(f"{kind}: no episode list")


def open_source(kind: str, path: Path, row: EpisodeRow | None = None) -> Source:
    """The source of an episode target, or of ``row`` of a list target."""
    if kind == "episode":
        return RecordedSource(path)
    if kind == "dataset":
        return RecordedSource(row.key)
    if kind == "eval":
        from ..eval.results import read_records

        return EvalSource(path, {"key": row.key, **read_records(path)[row.key]})
    if kind == "replay":
        return ReplaySource(row.key if row is not None else path)
    raise ValueError(f"{kind}: nothing to play back")
