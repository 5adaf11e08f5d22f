"""How a run shows its progress: a live bar on a terminal; in a log file (stderr not a terminal) a plain line at
most every ``PLAIN_EVERY_S`` seconds (and at the last step) instead of the bar's carriage-return redraws, which
would fill the file with one update per step."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

PLAIN_EVERY_S = 10.0


def on_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default: stderr, where progress goes) is a terminal."""
    stream = stream or sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


class Progress:
    """Steps ``initial``..``total`` of a run named ``desc``; ``enabled`` False shows nothing."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True, desc: str = "train",
                 stream: TextIO | None = None, every_s: float = PLAIN_EVERY_S):
        self.stream = stream or sys.stderr
        self.total, self.desc, self.every_s = total, desc, every_s
        live = enabled and on_terminal(self.stream)
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, file=self.stream,
                        disable=not live)
        self.plain = enabled and not live
        self.last = -float("inf")

    def step(self) -> None:
        """One step done."""
        self.bar.update(1)

    def report(self, step: int, values: dict[str, float]) -> None:
        """The logged values at ``step``: on the bar, or as a plain line when one is due."""
        if not self.plain:
            self.bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}",
                                 sps=f"{values['samples_per_s']:.1f}")
            return
        now = time.monotonic()
        if now - self.last < self.every_s and step < self.total:
            return
        self.last = now
        print(f"{self.desc}: step {step}/{self.total} ({100 * step / self.total:.0f}%): loss {values['loss']:.4f}, "
              f"lr {values['lr']:.2e}, {values['samples_per_s']:.1f} samples/s", file=self.stream, flush=True)

    def close(self) -> None:
        self.bar.close()
