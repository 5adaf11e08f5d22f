"""Playback of an episode, a dataset, an evaluation or a replay: the twin posed at each step in 3D, the
recorded frames beside the twin's, plots with a cursor at the step, and for a list target an episode picker
(sortable by name, success, seed, steps or reason)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from .plots import CursorPlot
from .scene3d import SceneView
from .sources import SORT_KEYS, EpisodeRow, Source, episode_rows, open_source, sort_rows
from .widgets import ImagePanel, Timeline, twin_images

if TYPE_CHECKING:
    import viser

    from .app import ViewerOptions
    from .targets import Target
    from .worker import Worker

IMAGE_PERIOD_S = 0.1  # while playing, camera images are rendered at most this often (poses every step)


class PlaybackPanel:
    def __init__(self, server: viser.ViserServer, worker: Worker, target: Target, opts: ViewerOptions):
        self.server, self.worker, self.target, self.opts = server, worker, target, opts
        gui = server.gui
        self.source: Source | None = None
        self.scene: SceneView | None = None
        self.plots: list[CursorPlot] = []
        self.rows: list[EpisodeRow] = []
        self._imaged = 0.0  # when camera images were last rendered
        self.title = gui.add_markdown(f"**{target.kind}** `{target.path}`")
        if target.kind in ("dataset", "eval", "replay") and not (target.path / "report.json").is_file():
            self.rows = episode_rows(target.kind, target.path)
            if not self.rows:
                raise ValueError(f"{target.path}: no episodes to view")
            self.sort = gui.add_dropdown("sort by", SORT_KEYS, initial_value="name")
            self.picker = gui.add_dropdown("episode", [r.label() for r in sort_rows(self.rows, "name")])
            self.sort.on_update(lambda _e: self.worker.submit(self._resort))
            self.picker.on_update(lambda e: e.client is not None and self.worker.submit(self._picked))
        self.info = gui.add_markdown("")
        self.timeline = Timeline(gui, worker, self.show)
        self.images = ImagePanel(gui)
        self.plot_folder = gui.add_folder("plots")
        self.open(sort_rows(self.rows, "name")[0] if self.rows else None)

    @property
    def env(self):  # noqa: ANN201 - the current twin (a TwinEnv)
        return self.source.env

    def _resort(self) -> None:
        current = self.picker.value
        labels = [r.label() for r in sort_rows(self.rows, self.sort.value)]
        self.picker.options = labels
        self.picker.value = current

    def _picked(self) -> None:
        row = next(r for r in self.rows if r.label() == self.picker.value)
        self.open(row)

    def open(self, row: EpisodeRow | None) -> None:
        """Play ``row`` of a list target (None: the target itself). Worker thread."""
        self.timeline.pause()
        old = self.source
        src = open_source(self.target.kind, self.target.path, row)
        if old is not None:
            old.close()
        self.source = src
        if self.scene is not None:
            self.scene.remove()
        self.scene = SceneView(self.server, src.env, splats=self.opts.splats)
        self.images.clear()
        for p in self.plots:
            p.remove()
        with self.plot_folder:
            self.plots = [CursorPlot(self.server.gui, title, series) for title, series in src.plots.items() if series]
        self.info.content = f"`{src.title}` {src.steps} steps at {src.fps:g} Hz. {src.info}"
        self.timeline.reset(src.steps, src.fps)

    def show(self, t: int) -> None:
        """Step ``t``: the twin posed there; its camera images rendered too, except while playing faster than
        :data:`IMAGE_PERIOD_S` apart (CPU renders of two views take longer than a frame: poses keep the rate)."""
        src = self.source
        src.put(t)
        now = time.monotonic()
        if self.timeline.playing and now - self._imaged < IMAGE_PERIOD_S and t != src.steps - 1:
            self.scene.update(None)
        else:
            self._imaged = now
            twin = twin_images(src.env)
            self.scene.update(twin)
            self.images.show(twin, src.recorded(t))
        for p in self.plots:
            p.set_cursor(t)

    def close(self) -> None:
        self.timeline.pause()
        if self.source is not None:
            self.source.close()
