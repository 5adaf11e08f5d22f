"""Progress of a long run (training, ``dostwins collect``, ``dostwins eval``): a tqdm bar on a terminal, plain lines
elsewhere. The one progress display of both packages (a leaf: it imports nothing of the project).

Off a terminal (a log file, ``nohup``, a SLURM job) a bar is an unreadable stream of carriage returns, so
there a :class:`Progress` writes one plain line when it starts, after the first update, at most every
``every_s`` seconds after that (10 by default; ``DEXVLA_PROGRESS_S`` sets another) and at the end::

    collect pick_cube: 12/50 episodes (12 written, 0 failed), 4.1 episodes/min, about 9 min left
    train: 1200/2000 steps (loss 0.0412, lr 3.0e-04, 96.1 samples/s), 412.0 steps/min, about 2 min left
"""

from __future__ import annotations

import os
import sys
import time
from typing import IO, Any

from tqdm import tqdm

EVERY_S = 10.0  # seconds between two lines off a terminal
EVERY_ENV = "DEXVLA_PROGRESS_S"


class Progress:
    """``update(n, status)`` after each finished item (``status`` None keeps the last one); ``close()`` (or a
    ``with`` block) at the end. Writes to ``stream`` (default: ``sys.stderr`` when made): a bar when it is a
    terminal, lines when it is not, nothing when not ``enabled``."""

    def __init__(self, desc: str, total: int, initial: int = 0, unit: str = "episodes", enabled: bool = True,
                 every_s: float | None = None, stream: IO[str] | None = None):
        self.desc, self.total, self.unit, self.enabled = desc, int(total), unit, enabled
        self.done = self._start = int(initial)
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = _every_s() if every_s is None else float(every_s)
        self._t0 = time.monotonic()
        self._last = -float("inf")
        self._shown = self.done  # the count the last line showed
        self._status = ""
        self.bar: Any = None
        if not enabled:
            return
        if on_terminal(self.stream):
            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit.rstrip("s") or unit,
                            dynamic_ncols=True, file=self.stream)
        else:
            self._line(f"{self.done}/{self.total} {unit} done, {self.total - self.done} to run")

    def update(self, n: int = 1, status: str | None = None) -> None:
        self.done += n
        if status is not None:
            self._status = status
            if self.bar is not None:
                self.bar.set_postfix_str(status, refresh=False)
        if self.bar is not None:
            self.bar.update(n)
        elif self.enabled:
            now = time.monotonic()
            if self.done - self._start == n or self.done >= self.total or now - self._last >= self.every_s:
                self._line(self.summary(now))

    def summary(self, now: float | None = None) -> str:
        """``12/50 episodes (status), 4.1 episodes/min, about 9 min left``."""
        elapsed = (time.monotonic() if now is None else now) - self._t0
        ran = self.done - self._start
        text = f"{self.done}/{self.total} {self.unit}" + (f" ({self._status})" if self._status else "")
        if ran > 0 and elapsed > 0:
            rate = ran / elapsed * 60
            text += f", {rate:.1f} {self.unit}/min"
            left = (self.total - self.done) / rate if self.done < self.total else 0.0
            if left:
                text += f", about {left:.0f} min left" if left >= 1 else f", about {left * 60:.0f} s left"
        return text

    def _line(self, text: str) -> None:
        self._last, self._shown = time.monotonic(), self.done
        print(f"{self.desc}: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        """Ends the bar; off a terminal, a last line if the count moved since the last one."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.enabled and self.done != self._shown:
            self._line(self.summary())

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _every_s() -> float:
    value = os.environ.get(EVERY_ENV, "")
    try:
        return float(value) if value else EVERY_S
    except ValueError:
        raise ValueError(f"{EVERY_ENV}: expected seconds between progress lines, got {value!r}") from None


def on_terminal(stream: IO[str] | None = None) -> bool:
    """Whether ``stream`` (default: stderr, where progress goes) is a terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no such method, or a closed stream
        return False
