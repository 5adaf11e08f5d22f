"""Live mode: a rollout of a policy in a scene's twin, in the browser. The policy is a server URL or a
checkpoint folder (served like the evaluator serves one: a tied ``dexvla serve --verify`` child); the twin is
built the way evaluation builds it from the policy's ``/v1/info`` (its cameras, their size, its controller,
:func:`dostwins.eval.runner.twin_setup`). The user can play/pause, step, reset with a new seed and re-prompt
(the text box; empty: the task's prompt); each chunk request's round-trip time is shown."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .scene3d import SceneView
from .scene_env import scene_env
from .widgets import ImagePanel

if TYPE_CHECKING:
    import viser

    from .app import ViewerOptions
    from .worker import Worker


def policy_url(policy: str) -> tuple[str, Any]:
    """(URL, the server process when one was started for a checkpoint folder, else None)."""
    if policy.startswith(("http://", "https://")):
        return policy, None
    if Path(policy).is_dir():
        from ..eval.submission import for_checkpoint

        proc = for_checkpoint(policy)
        return proc.start(), proc
    raise ValueError(f"--policy {policy}: neither an http(s):// URL nor a checkpoint folder")


class LivePanel:
    def __init__(self, server: viser.ViserServer, worker: Worker, scene: Path, opts: ViewerOptions):
        from dexvla.serve.client import DexClient, PolicyClient

        from ..eval.runner import twin_setup

        self.server, self.worker = server, worker
        self.url, self.proc = policy_url(str(opts.policy))
        try:
            self.client = DexClient(PolicyClient(self.url, timeout=30.0), "sync")
            info = self.client.info
            setup = twin_setup(info)
            self.env = scene_env(scene, robot=info.robot or None, controller=setup.controller, views=setup.views,
                                 image_size=setup.size)
        except BaseException:
            if self.proc is not None:
                self.proc.stop()
            raise
        gui = server.gui
        gui.add_markdown(f"**live** `{scene.name}`: {info.policy} ({info.model}) at `{self.url}`")
        self.play = gui.add_button("Play")
        self.step_button = gui.add_button("Step")
        self.seed = gui.add_number("seed", initial_value=int(opts.seed), step=1)
        self.reset_button = gui.add_button("Reset")
        self.prompt = gui.add_text("prompt", initial_value="")
        self.status = gui.add_markdown("")
        self.images = ImagePanel(gui)
        self.play.on_click(lambda _e: self.worker.submit(self.toggle))
        self.step_button.on_click(lambda _e: self.worker.submit(self.step))
        self.reset_button.on_click(lambda _e: self.worker.submit(lambda: self.reset(int(self.seed.value))))
        self.steps = 0
        self.latency_ms: float | None = None
        self.scene = SceneView(server, self.env, splats=opts.splats)
        self.reset(int(opts.seed))

    @property
    def playing(self) -> bool:
        return self.play.label == "Pause"

    def toggle(self) -> None:
        if self.playing:
            self.pause()
        else:
            self.play.label = "Pause"
            self.worker.set_tick(self._tick, 0.0)

    def pause(self) -> None:
        self.play.label = "Play"
        self.worker.set_tick(None)

    def reset(self, seed: int) -> None:
        self.pause()
        self.obs = self.env.reset(seed)
        self.client.reset()
        self.steps, self.done = 0, False
        self.seed_used = seed
        self._draw("reset")

    def step(self) -> None:
        """One control step: the policy's action for the current observation, then the twin's step."""
        text = str(self.prompt.value).strip()
        n = len(self.client.timings)
        t0 = time.perf_counter()
        action = self.client.act(self.obs, prompt=text or None)
        if len(self.client.timings) > n:  # this step asked the server for a chunk
            self.latency_ms = 1000 * (time.perf_counter() - t0)
        self.obs, _r, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.done = terminated or truncated
        self._draw("success" if info["success"] else ("horizon reached" if truncated else ""))

    def _draw(self, note: str) -> None:
        self.scene.update(self.obs["images"])
        self.images.show(self.obs["images"])
        lat = "-" if self.latency_ms is None else f"{self.latency_ms:.1f} ms"
        prompt = str(self.prompt.value).strip() or self.obs["prompt"]
        self.status.content = (f"seed {self.seed_used}, step **{self.steps}**, policy latency {lat} (per chunk "
                               f"request), prompt: *{prompt}*" + (f" - {note}" if note else ""))

    def _tick(self) -> float | None:
        start = time.perf_counter()
        self.step()
        if self.done:
            self.play.label = "Play"
            return None
        return max(0.0, 1.0 / self.env.task.control_hz - (time.perf_counter() - start))

    def close(self) -> None:
        self.pause()
        self.client.close()
        self.env.close()
        if self.proc is not None:
            self.proc.stop()
