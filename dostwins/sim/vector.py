"""A Gymnasium vector env over a :class:`dostwins.sim.TwinBatch`: ``num_envs`` twins of one task stepped
together on the ``mujoco`` or ``mjwarp`` backend.

    env = TwinVectorEnv("pick_cube", num_envs=64, backend="mjwarp", controller="joint")
    obs, info = env.reset(seed=0)                  # world i's episode seed: seed + i, then drawn per episode
    obs, reward, terminated, truncated, info = env.step(actions)   # actions: (num_envs, action_dim)

Observations batch the single twin's (:func:`dostwins.gym.twin_spaces`): ``images[view]`` (N, H, W, 3),
``state`` (N, D), ``prompt`` a tuple of N strings. Autoreset is Gymnasium's next-step mode: the step after a world
ends resets it (its reward 0, not terminated); ``info["success"]``, ``info["progress"]`` and ``info["seed"]``
hold per-world values.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ..gym import twin_spaces
from .batch import DEFAULT_BACKEND, TwinBatch


class SeededVectorEnv(gymnasium.vector.VectorEnv):
    """The episode seeds of a vector env of twins: world i's first seed + i when a reset names one, else drawn
    from the env's generator, as every later episode's (``_seeds``: each world's current episode seed)."""

    num_envs: int
    _seeds: np.ndarray

    def _draw_seeds(self, ids: list[int]) -> dict[int, int]:
        seeds = {i: int(self.np_random.integers(2**31)) for i in ids}
        for i, s in seeds.items():
            self._seeds[i] = s
        return seeds

    def _reset_seeds(self, seed: int | None) -> dict[int, int]:
        """World -> episode seed for a reset of every world (after ``super().reset(seed=seed)``)."""
        if seed is None:
            return self._draw_seeds(list(range(self.num_envs)))
        seeds = {i: seed + i for i in range(self.num_envs)}
        self._seeds[:] = list(seeds.values())
        return seeds


class TwinVectorEnv(SeededVectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, task: str = "pick_cube", num_envs: int = 2, backend: str = DEFAULT_BACKEND,
                 device: str | None = None, **env_kwargs: Any):
        self.batch = TwinBatch(task, num_envs, backend=backend, device=device, **env_kwargs)
        self.num_envs = num_envs
        self.single_action_space, self.single_observation_space = twin_spaces(self.batch.worlds[0])
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._ended = np.zeros(num_envs, dtype=bool)
        self._seeds = np.zeros(num_envs, dtype=np.int64)

    def _stack(self, obs: list[dict[str, Any]]) -> dict[str, Any]:
        views = self.single_observation_space["images"].keys()
        return {"images": {v: np.stack([o["images"][v] for o in obs]) for v in views},
                "state": np.stack([o["state"] for o in obs]).astype(np.float32),
                "prompt": tuple(o["prompt"] for o in obs)}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, Any], dict]:
        super().reset(seed=seed)
        ids = list(range(self.num_envs))
        obs = self.batch.reset(self._reset_seeds(seed))
        self._ended[:] = False
        return self._stack([obs[i] for i in ids]), {"seed": self._seeds.copy()}

    def step(self, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions have shape {actions.shape}, this vector env takes {self.action_space.shape}")
        ended = [i for i in range(self.num_envs) if self._ended[i]]
        restarted = self.batch.reset(self._draw_seeds(ended)) if ended else {}
        out = self.batch.step({i: actions[i] for i in range(self.num_envs) if not self._ended[i]})
        obs, reward = [], np.zeros(self.num_envs)
        term, trunc = np.zeros(self.num_envs, dtype=bool), np.zeros(self.num_envs, dtype=bool)
        success = np.zeros(self.num_envs, dtype=bool)
        progress: list[dict[str, float]] = []
        for i in range(self.num_envs):
            if i in restarted:
                obs.append(restarted[i])
                progress.append({})
                continue
            o, r, te, tr, info = out[i]
            obs.append(o)
            reward[i], term[i], trunc[i], success[i] = r, te, tr, info["success"]
            progress.append(info["progress"])
        self._ended = term | trunc
        return self._stack(obs), reward, term, trunc, {"success": success, "progress": progress,
                                                      "seed": self._seeds.copy()}

    def close_extras(self, **kwargs: Any) -> None:
        self.batch.close()
