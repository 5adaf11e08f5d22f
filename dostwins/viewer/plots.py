"""Time series in the viewer's panel (viser's uPlot element) with a cursor: the current step drawn as a dot on
every line (uPlot's ``points.filter``: only that index), moved by re-sending the series settings, never the
data."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import viser

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf")


class CursorPlot:
    """Lines ``series`` (label -> values per step, NaN: no value) over steps 0..N-1, with a cursor at a step."""

    def __init__(self, gui: viser.GuiApi, title: str, series: dict[str, np.ndarray], height: int = 180):
        self.labels = list(series)
        n = len(next(iter(series.values()))) if series else 0
        self.steps = n
        data = (np.arange(n, dtype=np.float64), *(np.asarray(v, np.float64) for v in series.values()))
        self.cursor = 0
        self.handle = gui.add_uplot(data, self._series(0), title=title, height=height,
                                    scales={"x": {"time": False}}, legend={"show": len(self.labels) <= 10})

    def _series(self, t: int) -> tuple[dict, ...]:
        lines = tuple({"label": lab, "stroke": PALETTE[i % len(PALETTE)], "width": 1.5,
                       "points": {"show": True, "size": 7, "filter": (t,), "fill": PALETTE[i % len(PALETTE)]}}
                      for i, lab in enumerate(self.labels))
        return ({"label": "step"}, *lines)

    def set_cursor(self, t: int) -> None:
        if t == self.cursor:
            return
        self.cursor = int(t)
        self.handle.series = self._series(self.cursor)

    def remove(self) -> None:
        self.handle.remove()


def named_columns(values: np.ndarray, names: list[str] | None, prefix: str) -> dict[str, np.ndarray]:
    """Columns of a (N, D) array by name (``names`` when they fit, else ``<prefix>0..``)."""
    values = np.asarray(values, np.float64).reshape(len(values), -1)
    if not names or len(names) != values.shape[1]:
        names = [f"{prefix}{k}" for k in range(values.shape[1])]
    return {n: values[:, k] for k, n in enumerate(names)}
