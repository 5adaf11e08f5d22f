"""Launches replayed from a captured graph, shared by the mjwarp backend's control periods
(:meth:`dostwins.sim.mjwarp.WarpPhysics.advance`, keyed by the period's physics steps) and the whole device step
(:meth:`dostwins.sim.device_step.DeviceStep.step`, one key).

    replay = GraphReplay(device)
    replay.run(key, launches)   # 1st call of a key: the launches run (the kernels compile)
    replay.run(key, launches)   # 2nd: captured as a graph (a CUDA graph on a GPU; Warp captures on its CPU too), run
    replay.run(key, launches)   # later: the key's graph replayed, ``launches`` not called

Capture only records launches, so it follows a first, direct run: a kernel's compile and module load happen
outside the capture.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any


class GraphReplay:
    def __init__(self, device: Any, enabled: bool = True):  # noqa: ANN401 - a warp device or its name
        """Graphs of launches on ``device``, one per key. ``enabled`` False: every call runs its launches."""
        import warp as wp

        self._wp = wp
        self.device = wp.get_device(device)
        self.enabled = enabled
        self.graphs: dict[Hashable, Any] = {}  # key -> its captured graph
        self._ran: set[Hashable] = set()  # keys whose launches ran once (compiled)

    def run(self, key: Hashable, launches: Callable[[], None]) -> None:
        """``launches`` (a function that only launches on this device, so capturable) run once for ``key``: directly
        at the key's first call, captured and replayed at its second, its graph replayed from then on."""
        wp = self._wp
        with wp.ScopedDevice(self.device):
            if not self.enabled or key not in self._ran:
                launches()
                self._ran.add(key)
                return
            graph = self.graphs.get(key)
            if graph is None:
                with wp.ScopedCapture(self.device) as cap:
                    launches()
                graph = self.graphs[key] = cap.graph
            wp.capture_launch(graph)
