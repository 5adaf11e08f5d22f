"""GUI pieces the panels share: the camera images (recorded beside the twin's), the timeline (slider,
play/pause, speed, step) and the twin's camera renders."""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    import viser

    from ..env import TwinEnv
    from .worker import Worker

SPEEDS = (0.25, 4.0)  # playback speed range (x the recording's rate)


def twin_images(env: TwinEnv) -> dict[str, np.ndarray]:
    """Each view of ``env`` rendered at its current state."""
    if env.renderer is None:
        return {}
    return {v: env.renderer.rgb(env.data, cam) for v, (cam, _size) in env.views.items()}


def _fit_height(img: np.ndarray, h: int) -> np.ndarray:
    if img.shape[0] == h:
        return img
    import cv2

    return cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h), interpolation=cv2.INTER_AREA)


class ImagePanel:
    """One GUI image per label: the recorded frame (when given) beside the twin's."""

    def __init__(self, gui: viser.GuiApi, title: str = "cameras"):
        self.gui = gui
        self.folder = gui.add_folder(title)  # made now: the images stay where the panel put them
        self.handles: dict[str, viser.GuiImageHandle] = {}

    def show(self, twin: dict[str, np.ndarray], recorded: dict[str, np.ndarray] | None = None) -> None:
        recorded = recorded or {}
        items = {}
        for label, img in recorded.items():
            if label in twin:
                items[f"{label}: recorded | twin"] = np.hstack([_fit_height(img, twin[label].shape[0]), twin[label]])
            else:
                items[label] = img
        for label, img in twin.items():
            if label not in recorded:
                items[f"{label}: twin"] = img
        for label, img in items.items():
            h = self.handles.get(label)
            if h is None:
                with self.folder:
                    self.handles[label] = self.gui.add_image(img, label=label, format="jpeg", jpeg_quality=85)
            else:
                h.image = img

    def clear(self) -> None:
        for h in self.handles.values():
            h.remove()
        self.handles.clear()


class Timeline:
    """Slider over steps, Play/Pause, Prev/Next and speed; ``show(t)`` runs on the worker for every step shown.
    Playing advances at ``fps x speed`` steps per second (frames are dropped when drawing is slower)."""

    def __init__(self, gui: viser.GuiApi, worker: Worker, show: Callable[[int], None]):
        self.worker, self._show = worker, show
        self.steps, self.fps, self.t = 1, 10.0, 0
        self.slider = gui.add_slider("step", min=0, max=1, step=1, initial_value=0)
        self.play = gui.add_button("Play")
        row = gui.add_button_group("step by", ("Prev", "Next"))
        self.speed = gui.add_slider("speed", min=SPEEDS[0], max=SPEEDS[1], step=0.25, initial_value=1.0)
        self.slider.on_update(self._slid)
        self.play.on_click(lambda _e: self.worker.submit(self.toggle))
        row.on_click(lambda e: self.worker.submit(lambda: self.go(self.t + (1 if e.target.value == "Next" else -1))))
        self._last = 0.0

    def reset(self, steps: int, fps: float) -> None:
        """A new episode of ``steps`` frames (worker thread)."""
        self.pause()
        self.steps, self.fps = max(1, steps), float(fps)
        self.slider.max = max(1, self.steps - 1)
        self.go(0)

    @property
    def playing(self) -> bool:
        return self.play.label == "Pause"

    def _slid(self, event: viser.GuiEvent) -> None:
        if event.client is None:  # our own assignment in go()
            return
        t = int(self.slider.value)
        self.worker.submit(lambda: self.go(t))

    def go(self, t: int) -> None:
        """Show step ``t`` (clipped to the episode; worker thread)."""
        import time

        t = int(np.clip(t, 0, self.steps - 1))
        self._show(t)
        self.t = t  # once shown (what a reader of ``t`` may look at is drawn)
        self._last = time.monotonic()
        self.slider.value = t

    def toggle(self) -> None:
        self.pause() if self.playing else self.start()

    def start(self) -> None:
        if self.t >= self.steps - 1:
            self.go(0)
        self.play.label = "Pause"
        self.worker.set_tick(self._tick, 0.0)

    def pause(self) -> None:
        self.play.label = "Play"
        self.worker.set_tick(None)

    def _tick(self) -> float | None:
        import time

        period = 1.0 / (self.fps * float(self.speed.value))
        late = time.monotonic() - self._last
        skip = max(1, int(late / period)) if late > 1.5 * period else 1  # drop frames we had no time to draw
        if self.t + skip > self.steps - 1:
            self.go(self.steps - 1)
            self.play.label = "Play"
            return None
        self.go(self.t + skip)
        return period
