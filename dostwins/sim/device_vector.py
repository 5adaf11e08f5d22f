"""A Gymnasium vector env stepped wholly on the ``mjwarp`` device: observations, rewards and flags as torch tensors
there (reinforcement learning and throughput at GPU speed, images included).

    env = DeviceVectorEnv("pick_cube", num_envs=4096, controller="ee_abs")
    obs, info = env.reset(seed=0)                 # world i's episode seed: seed + i, then drawn per episode
    obs, reward, terminated, truncated, info = env.step(actions)   # actions: (num_envs, action_dim) torch or numpy
    obs["images"]["wrist"]                        # torch uint8 (num_envs, H, W, 3) on the device

Each step is :class:`~dostwins.sim.device_step.DeviceStep` (the controller, drive, physics, the task's check, one
graph) and, unless ``images=False``, :class:`~dostwins.sim.device_cameras.DeviceCameras` (the cameras rendered
on the device). ``reward`` is the task's success (1.0 / 0.0), ``terminated`` success or an action that held NaN or
inf (that world held its targets), ``truncated`` the horizon reached. Autoreset is Gymnasium's same-step mode: a
world that ends is reset within that step (on the host, then loaded: the only host work of a step), ``obs`` holds
its new episode's first observation and ``info["final_state"]`` its last state. Tensors returned are copies (kept
valid across steps); ``info`` also holds ``success``, ``steps`` and ``seed`` per world. Spaces are those of
:class:`~dostwins.sim.vector.TwinVectorEnv` (numpy dtypes and bounds; the values come as torch tensors).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ..gym import twin_spaces
from .batch import TwinBatch
from .device_cameras import DeviceCameras
from .device_step import DeviceStep
from .vector import SeededVectorEnv


class DeviceVectorEnv(SeededVectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, task: str = "pick_cube", num_envs: int = 2, device: str | None = None, images: bool = True,
                 horizon: int | None = None, **env_kwargs: Any):
        """``device``: the Warp device (default: ``cuda`` when there is one); ``images``: render the views (mesh
        cameras) into the observations; ``horizon``: control steps to truncation (default the task's); the rest as
        :class:`~dostwins.sim.TwinBatch` (``controller``, ``views``, ``image_size``, ``robot``, ``scene``...)."""
        import torch

        self._torch = torch
        if "render" in env_kwargs:
            raise ValueError("DeviceVectorEnv renders on the device: pass images=True/False, not render")
        self.batch = TwinBatch(task, num_envs, backend="mjwarp", device=device, render=False, **env_kwargs)
        phys = self.batch.physics
        self.cameras = DeviceCameras(phys, render_mode=env_kwargs.get("render_mode")) if images else None
        self.device_step = DeviceStep(phys, horizon=horizon, cameras=self.cameras)
        self.num_envs = num_envs
        single_action, single_obs = twin_spaces(self.batch.worlds[0])
        if not images:
            single_obs = gymnasium.spaces.Dict({k: v for k, v in single_obs.spaces.items() if k != "images"})
        self.single_action_space, self.single_observation_space = single_action, single_obs
        self.action_space = batch_space(single_action, num_envs)
        self.observation_space = batch_space(single_obs, num_envs)
        self._seeds = np.zeros(num_envs, dtype=np.int64)

    def _tensor(self, a: Any) -> Any:  # noqa: ANN401 - a warp array -> a torch tensor of its own
        import warp as wp

        return wp.to_torch(a).clone()

    def _observe(self) -> dict[str, Any]:
        r = self.device_step.result
        obs: dict[str, Any] = {"state": self._tensor(r.state),
                               "prompt": tuple(w.prompt for w in self.batch.worlds)}
        if r.images is not None:
            obs["images"] = {v: self._tensor(a) for v, a in r.images.items()}
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, Any], dict]:
        super().reset(seed=seed)
        self.device_step.reset(self._reset_seeds(seed))
        return self._observe(), {"seed": self._seeds.copy()}

    def step(self, actions: Any) -> tuple[dict[str, Any], Any, Any, Any, dict]:  # noqa: ANN401 - torch or numpy
        torch = self._torch
        r = self.device_step.step(actions)
        success = self._tensor(r.success).bool()
        terminated = success | self._tensor(r.invalid).bool()
        truncated = self._tensor(r.steps) >= self.device_step.horizon
        truncated &= ~terminated
        info: dict[str, Any] = {"success": success, "steps": self._tensor(r.steps),
                                "final_state": self._tensor(r.state)}
        ended = [int(i) for i in torch.nonzero(terminated | truncated).flatten().cpu()]
        if ended:
            self.device_step.reset(self._draw_seeds(ended))
        info["seed"] = self._seeds.copy()
        return self._observe(), success.float(), terminated, truncated, info

    def close_extras(self, **kwargs: Any) -> None:
        self.batch.close()
