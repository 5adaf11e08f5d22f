"""A running viewer: the viser server, the worker thread that owns the twin, and the panel for the target
(playback of episodes, datasets, evaluations and replays; live rollouts against a policy; teleoperation of a
scene). :func:`open_viewer` is what ``dostwins view`` and the tests start."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dexvla.data.imagesize import ImageSize

from .targets import Target, detect
from .worker import Worker

if TYPE_CHECKING:
    import viser

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
EYE = np.array([1.45, -1.15, 0.85])  # a client's first view: from here (relative to the robot base) ...
LOOK = np.array([0.35, 0.0, 0.15])  # ... at this point


@dataclass
class ViewerOptions:
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT  # 0: any free port
    policy: str | None = None  # live mode: a policy server URL or a checkpoint folder
    record: Path | None = None  # teleoperation: the Dexdata dataset recorded episodes go to
    seed: int = 0  # live mode and teleoperation: the first reset's seed
    splats: bool = True  # draw the scene's scanned splats
    size: ImageSize | None = None  # teleoperation: every view's size (None: the scene's cameras')


class Viewer:
    """``target`` in the browser at :attr:`url` until :meth:`close`."""

    def __init__(self, target: Target, opts: ViewerOptions):
        import viser

        self.target, self.opts = target, opts
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the command prints the URL
            self.server: viser.ViserServer = viser.ViserServer(host=opts.host, port=opts.port,
                                                               label="dostwins view", verbose=False)
        self.worker = Worker()
        self.panel: Any = None
        try:
            self.server.scene.set_up_direction("+z")
            self.server.on_client_connect(self._on_connect)
            self.panel = self.worker.call(self._make_panel, timeout=600)
        except BaseException:
            self.close()
            raise

    def _make_panel(self) -> Any:
        kind = self.target.kind
        if kind == "scene" and self.opts.policy:
            from .live import LivePanel

            return LivePanel(self.server, self.worker, self.target.path, self.opts)
        if kind == "scene":
            from .teleop import TeleopPanel

            return TeleopPanel(self.server, self.worker, self.target.path, self.opts)
        from .playback import PlaybackPanel

        return PlaybackPanel(self.server, self.worker, self.target, self.opts)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    @property
    def env(self) -> Any:
        return self.panel.env

    @property
    def scene(self) -> Any:
        return self.panel.scene

    def _on_connect(self, client: viser.ClientHandle) -> None:
        panel = self.panel
        base = np.zeros(3) if panel is None else np.asarray(panel.env.scene.base_pos, np.float64)
        client.camera.position = base + EYE
        client.camera.look_at = base + LOOK
        client.camera.up_direction = (0.0, 0.0, 1.0)

    def close(self) -> None:
        if self.panel is not None:
            try:
                self.worker.call(self.panel.close, timeout=60)
            except Exception as e:  # noqa: BLE001 - closing goes on
                print(f"viewer: closing: {type(e).__name__}: {e}", flush=True)
        self.worker.close()
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def open_viewer(target: str | Path | Target, opts: ViewerOptions | None = None) -> Viewer:
    """Start a viewer of ``target`` (see :func:`dostwins.viewer.targets.detect`); a bad target is a one-line
    ValueError / FileNotFoundError before any server starts."""
    t = target if isinstance(target, Target) else detect(target)
    opts = opts or ViewerOptions()
    if opts.policy and t.kind != "scene":
        raise ValueError(f"--policy: live mode runs on a scene, not on {t.kind} {t.path}")
    if opts.policy and not opts.policy.startswith(("http://", "https://")) and not Path(opts.policy).is_dir():
        raise ValueError(f"--policy {opts.policy}: neither an http(s):// URL nor a checkpoint folder")
    return Viewer(t, opts)
