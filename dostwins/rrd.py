"""Rerun recordings (``.rrd``) of twin episodes: ``--rrd`` of ``dostwins replay``, ``collect`` and ``eval``.

Each recording is written by its own :class:`rerun.RecordingStream` (never rerun's global one), so one process
may write several (collection and evaluation workers write one per episode). Everything sits on two timelines:
``step`` (the control step) and ``time`` (seconds into the episode). Entities::

    cameras/<view>[/recorded|/twin]   images (JPEG, quality JPEG_QUALITY)
    state/<name>, action/<name>       scalars, one entity per named dim
    joints/<name>/recorded|twin       scalars (replay)
    errors/<what>                     scalars (replay: tool position mm, orientation deg, joints rad, ...)
    world/ee/<arm>[/recorded|/twin]   the tool centre point: a point per step and its whole path as a 3D line
                                      (world frame, metres)

The file is complete (rerun writes its footer) once :meth:`Recording.close` disconnects the stream; open it with
``rerun FILE`` (a viewer of the installed rerun-sdk's release) or read it with ``rerun.chunk.RrdReader``.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:
    from .env import TwinEnv

JPEG_QUALITY = 90  # images in a recording: JPEG at this quality (a raw 640x480 frame is 0.9 MB)
APPLICATION = "dostwins"


class Recording:
    """One ``.rrd`` file being written; ``at(step)`` sets the time of what is logged next."""

    def __init__(self, path: str | Path, name: str, fps: float, jpeg_quality: int | None = JPEG_QUALITY):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = float(fps)
        self.jpeg_quality = jpeg_quality
        self.stream = rr.RecordingStream(APPLICATION, recording_id=str(uuid.uuid4()))
        self.stream.set_log_time_enabled(False)  # the episode's own timelines only: the file is reproducible
        self.stream.save(str(self.path))
        self.stream.send_recording_name(name)
        self._open = True

    def at(self, step: int) -> None:
        self.stream.set_time("step", sequence=int(step))
        self.stream.set_time("time", duration=step / self.fps)

    def image(self, entity: str, img: np.ndarray) -> None:
        im = self.rr.Image(np.ascontiguousarray(img))
        self.stream.log(entity, im.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else im)

    def values(self, prefix: str, names: Sequence[str], values: Sequence[float] | np.ndarray) -> None:
        """One scalar per name, at the current time: ``<prefix>/<name>``."""
        for n, v in zip(names, np.asarray(values, dtype=np.float64).reshape(-1), strict=True):
            self.stream.log(f"{prefix}/{n}", self.rr.Scalars([float(v)]))

    def point(self, entity: str, xyz: np.ndarray) -> None:
        self.stream.log(entity, self.rr.Points3D([np.asarray(xyz, dtype=np.float64)], radii=0.004))

    def path3d(self, entity: str, points: np.ndarray) -> None:
        """A whole trajectory [N, 3] as one static 3D line."""
        self.stream.log(entity, self.rr.LineStrips3D([np.asarray(points, dtype=np.float64)], radii=0.002),
                        static=True)

    def series(self, entity: str, values: np.ndarray) -> None:
        """A scalar at every step at once ([N] values from step 0)."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        steps = np.arange(len(v))
        self.stream.send_columns(entity, indexes=[self.rr.TimeColumn("step", sequence=steps),
                                                  self.rr.TimeColumn("time", duration=steps / self.fps)],
                                 columns=self.rr.Scalars.columns(scalars=v))

    def close(self) -> None:
        """Finish the file (rerun writes its footer on disconnect)."""
        if self._open:
            self._open = False
            self.stream.disconnect()


class TwinEpisodeRecording:
    """A twin episode as it runs (collection, evaluation): per step the views, state, action and each arm's tool
    centre point; the tools' paths when it closes."""

    def __init__(self, path: str | Path, env: TwinEnv, name: str):
        self.env = env
        self.rec = Recording(path, name, env.task.control_hz)
        c = env.controller
        self.state_names, self.action_names = c.state_names(), c.action_names()
        self.arms = [a.spec.name for a in env.scene.binding.arms]
        self.ee: list[list[np.ndarray]] = [[] for _ in self.arms]

    def step(self, t: int, obs: dict[str, Any], action: np.ndarray | None = None) -> None:
        """Step ``t``: the observation the action was chosen from, and the action (None: the final state)."""
        r, b = self.rec, self.env.scene.binding
        r.at(t)
        for view, img in obs.get("images", {}).items():
            r.image(f"cameras/{view}", img)
        r.values("state", self.state_names, obs["state"])
        if action is not None:
            r.values("action", self.action_names, action)
        for i, arm in enumerate(self.arms):
            pos = b.base_to_world(b.ee_pose(self.env.data, i)[0])[0]
            self.ee[i].append(pos)
            r.point(f"world/ee/{arm}", pos)

    def close(self) -> None:
        try:
            for arm, pts in zip(self.arms, self.ee, strict=True):
                if len(pts) > 1:
                    self.rec.path3d(f"world/ee/{arm}/path", np.asarray(pts))
        finally:
            self.rec.close()
