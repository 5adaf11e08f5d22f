"""Twin evaluation during training: a dexvla training callback that scores checkpoints on a suite.

    from dostwins.eval.callback import TwinEvalCallback

    class MyExp(OFTExp):
        def callbacks(self):
            return [TwinEvalCallback("demo", episodes=5, every=2)]

Every ``every``-th checkpoint is served in this process (on ``device``) and evaluated; the episodes land in
``<checkpoint>/twin_eval/`` and the success rates go to the training log as ``twin/<task>/success``.
"""

from __future__ import annotations

import logging
from pathlib import Path

from .runner import EvalConfig, evaluate

log = logging.getLogger("dostwins.eval")


class TwinEvalCallback:
    def __init__(self, suite: str = EvalConfig.suite, episodes: int | None = 5, every: int = 1, device: str = "cpu",
                 scheme: str = EvalConfig.scheme, workers: int = EvalConfig.workers,
                 max_steps: int | None = EvalConfig.max_steps, video: bool = False):
        """The evaluation's settings default to :class:`EvalConfig`'s, but for a short suite run (5 episodes per
        entry), no videos, and serving on the CPU."""
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.config = EvalConfig(suite=suite, episodes=episodes, scheme=scheme, workers=workers, video=video,
                                 max_steps=max_steps)
        self.every = every
        self.device = device
        self.seen = 0

    def on_checkpoint(self, step: int, path: Path) -> dict[str, float] | None:
        from dexvla.policies.runtime import Policy
        from dexvla.serve.server import PolicyServer, ServeConfig

        self.seen += 1
        if (self.seen - 1) % self.every:
            return None
        policy = Policy.from_checkpoint(path, device=self.device)
        with PolicyServer(policy, ServeConfig(port=0)) as server:
            results = evaluate(server.url, Path(path) / "twin_eval", self.config, progress=False)
        metrics = {f"twin/{task}/success": t["success_rate"] for task, t in results["tasks"].items()}
        metrics["twin/success"] = results["overall"]["success_rate"]
        log.info("step %d: twin success %.1f%% on %s", step, 100 * metrics["twin/success"], self.config.suite)
        return metrics
