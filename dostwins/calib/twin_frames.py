"""Recorded frames and the twin at the same states: what appearance calibration compares.

Episodes are named as ``dostwins replay`` takes them (an episode's jsonl, or a dataset folder: every episode) and
the twin is built and placed by replay's states mode (:mod:`dostwins.replay`): the twin of the recording (robot,
task, controller, recorded cameras at their recorded sizes, mismatches refused naming the field) in the given
scene, reset with the episode's seed, and put at a recorded line by its ``sim`` key (a twin recording) or by the
recorded joint states (a real robot's recording; tool poses through IK). Recorded frames of a camera with a
calibrated lens ``distortion`` are undistorted first, as replay compares them.

From each episode a few lines are drawn, evenly spread; their recorded frames are decoded once, and the twin is
rendered at them as often as a fit needs (each time under other light scales).

A real robot's recording has no object poses: the twin's objects stand where the scene's layout puts them, so
their pixels (and those of the real objects) disagree; calibrate appearance on episodes with the objects at the
scene's nominal layout, or with few of them in view.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dexvla.data.reader import DexdataReader
from dexvla.progress import Progress

from ..env import TwinEnv
from ..replay.episode import RecordedEpisode, episode_files, load_episode
from ..replay.options import ReplayOptions
from ..replay.run import Placer, recorded_motion
from ..replay.setup import Twin, build_twin
from ..replay.undistort import undistorter
from ..scene.appearance import LightScales


@dataclass
class Sample:
    """A recorded line (0-based) of an episode and its frames (view -> uint8 HxWx3, undistorted)."""

    episode: int  # index into the episodes
    line: int
    recorded: dict[str, np.ndarray]
    holdout: bool = False


@dataclass
class TwinFrame:
    """The twin's raw render of a view (before colour and background) and, for a camera with a background
    photo, the pixels it keeps (None otherwise)."""

    raw: np.ndarray
    mask: np.ndarray | None


def open_episodes(paths: list[str | Path]) -> list[RecordedEpisode]:
    """The episodes ``paths`` name: episode jsonl files, or dataset folders (every episode)."""
    readers: dict[Path, DexdataReader] = {}
    out = []
    for p in map(Path, paths):
        files = episode_files(p) if p.is_dir() else [p]
        for f in files:
            rec = load_episode(f, next((r for root, r in readers.items() if root in Path(f).absolute().parents),
                                       None))
            readers.setdefault(rec.root.absolute(), rec.reader)
            out.append(rec)
    if not out:
        raise ValueError(f"{', '.join(map(str, paths))}: no episodes")
    return out


class TwinAtStates:
    """The twins of ``episodes`` (one per dataset, the episode's seed each) in ``scene``, put at recorded lines."""

    def __init__(self, episodes: list[RecordedEpisode], scene: Path, render_mode: str | None = None):
        self.episodes = episodes
        opts = ReplayOptions(mode="states", scene=str(scene), render_mode=render_mode, video=False, html=False)
        built: dict[Path, Twin] = {}
        self.twins: list[Twin] = []
        try:
            for rec in episodes:
                root = rec.root.absolute()
                if root not in built:
                    built[root] = build_twin(rec, opts)
                seed = rec.record.get("seed")
                self.twins.append(replace(built[root], seed=None if seed is None else int(seed)))
        except Exception:
            for t in built.values():
                t.env.close()
            raise
        self.envs = list({id(t.env): t.env for t in built.values()}.values())
        self._placers = [Placer(rec, twin, recorded_motion(rec, twin)) for rec, twin in zip(episodes, self.twins)]

    @property
    def env(self) -> TwinEnv:
        """The first episode's twin (all of them render the same scene)."""
        return self.twins[0].env

    def views(self) -> list[str]:
        """The cameras the episodes recorded (meta.json names: the twin's view names)."""
        return [c.name for c in self.episodes[0].meta.cameras]

    def draw(self, views: list[str], per_episode: int, max_frames: int, holdout: float) -> list[Sample]:
        """``per_episode`` lines evenly spread over each episode (fewer per episode when there are many: at most
        ``max_frames`` in all). Held out (a ``holdout`` share, not fitted): whole episodes, the last ones, when
        there are two or more; else every k-th line of the one episode."""
        if per_episode < 1 or max_frames < 1:
            raise ValueError(f"frames per episode and the most frames must be >= 1, got {per_episode}, {max_frames}")
        if not 0 <= holdout < 1:
            raise ValueError(f"holdout must be in [0, 1), got {holdout}")
        n = min(len(self.episodes), max_frames)
        per = max(1, min(per_episode, max_frames // n))
        held_eps = set(range(n - max(1, int(round(holdout * n))), n)) if holdout > 0 and n >= 2 else set()
        every = max(2, int(round(1 / holdout))) if holdout > 0 and n == 1 else 0
        out: list[Sample] = []
        for e, rec in enumerate(self.episodes[:n]):
            lines = sorted({int(t) for t in np.linspace(0, rec.steps - 1, min(per, rec.steps)).round()})
            env = self.twins[e].env
            frames = {}
            for v in views:
                fix = undistorter(env, v)
                frames[v] = [fix(f) for f in rec.reader.frames(rec.index, rec.meta.camera(v).key, lines)]
            for k, t in enumerate(lines):
                held = e in held_eps or (every > 0 and k % every == every - 1)
                out.append(Sample(e, t, {v: frames[v][k] for v in views}, held))
        if all(s.holdout for s in out):
            raise ValueError(f"no frames left to fit after holding out {holdout:g}: lower the holdout or add frames")
        return out

    def render(self, samples: list[Sample], lights: LightScales, progress: Progress | None = None
               ) -> list[dict[str, TwinFrame]]:
        """Each sample's views rendered by its twin at its line, under ``lights``."""
        for env in self.envs:
            env.scene.set_light_scales(lights, "the light scales being fitted")
        out: list[dict[str, TwinFrame]] = []
        current: int | None = None
        for s in samples:
            twin = self.twins[s.episode]
            env = twin.env
            if s.episode != current:
                env.reset(twin.seed or 0)
                current = s.episode
            self._placers[s.episode].put(s.line)
            frame = {}
            for v in s.recorded:
                cam = env.views[v][0]
                frame[v] = TwinFrame(env.renderer.render(env.data, cam), env.renderer.foreground(env.data, cam))
            out.append(frame)
            if progress is not None:
                progress.update(1)
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()
