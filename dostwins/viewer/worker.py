"""The one thread that owns a viewer's twin: MuJoCo data and the GL context its cameras render with are used
from that thread only. GUI callbacks (viser runs them on its own threads) hand work to it with :meth:`submit`;
a playing timeline or a live rollout is its :meth:`set_tick`: a function run again after the delay it returns
(None: stop)."""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from typing import Any, Callable


class Worker:
    def __init__(self, name: str = "dostwins-viewer"):
        self._jobs: queue.Queue[tuple[Callable[[], Any], Future] | None] = queue.Queue()
        self._tick: Callable[[], float | None] | None = None
        self._next = 0.0
        self.errors: list[str] = []  # what failed in a job or tick (also printed); a viewer keeps running
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], Any]) -> Future:
        fut: Future = Future()
        self._jobs.put((fn, fut))
        return fut

    def call(self, fn: Callable[[], Any], timeout: float = 60.0) -> Any:
        """Run ``fn`` on the worker and return its result (its exception re-raised here)."""
        return self.submit(fn).result(timeout)

    def set_tick(self, fn: Callable[[], float | None] | None, delay: float = 0.0) -> None:
        """Run ``fn`` (on the worker) after ``delay`` s, then again after each delay it returns; None stops it."""
        def start() -> None:
            self._tick, self._next = fn, time.monotonic() + delay
        self.submit(start)

    @property
    def ticking(self) -> bool:
        return self._tick is not None

    def _run(self) -> None:
        while True:
            wait = None if self._tick is None else max(0.0, self._next - time.monotonic())
            try:
                job = self._jobs.get(timeout=wait)
            except queue.Empty:
                job = None
                self._run_tick()
                continue
            if job is None:
                return
            fn, fut = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except BaseException as e:  # noqa: BLE001 - handed back to the caller through the future
                fut.set_exception(e)
                self.errors.append(f"{type(e).__name__}: {e}")
            if self._tick is not None and time.monotonic() >= self._next:
                self._run_tick()

    def _run_tick(self) -> None:
        fn = self._tick
        if fn is None:
            return
        start = time.monotonic()
        try:
            delay = fn()
        except Exception as e:  # noqa: BLE001 - a failing frame stops playback, the viewer stays up
            self.errors.append(f"{type(e).__name__}: {e}")
            print(f"viewer: {type(e).__name__}: {e}", flush=True)
            delay = None
        if self._tick is fn:  # not replaced by a job meanwhile
            if delay is None:
                self._tick = None
            else:
                self._next = start + delay

    def close(self, timeout: float = 10.0) -> None:
        self._tick = None
        self._jobs.put(None)
        self._thread.join(timeout)
