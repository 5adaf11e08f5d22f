"""Gymnasium environments over :class:`dostwins.env.TwinEnv`.

    import gymnasium as gym
    import dostwins.gym  # registers the ids
    env = gym.make("dostwins/PickCube-v0", robot="panda", controller="ee_abs",
                   image_size=ImageSize(height=96, width=128))   # dexvla.data.imagesize; default the scene's

Observation: ``{"images": {view: uint8 HxWx3}, "state": float32[D], "prompt": str}``; action: the
controller's command (``Box``); reward 1 on the step that succeeds; ``terminated`` on success,
``truncated`` at the task's horizon; ``info["success"]`` and ``info["progress"]`` every step.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from dexvla.data.imagesize import ImageSize

from .env import TwinEnv
from .robots.controllers import DEFAULT_CONTROLLER
from .tasks.base import get_task, task_ids

PROMPT_CHARS = string.ascii_letters + string.digits + " ,.'-!?"


def twin_spaces(env: TwinEnv) -> tuple[spaces.Box, spaces.Dict]:
    """(action space, observation space) of one twin: its controller's bounded actions; images per view, the
    state and the prompt."""
    c = env.controller
    lo, hi = c.action_bounds()
    images = spaces.Dict({v: spaces.Box(0, 255, (size.height, size.width, 3), dtype=np.uint8)
                          for v, (_cam, size) in env.views.items()})
    return spaces.Box(lo, hi, dtype=np.float32), spaces.Dict({
        "images": images,
        "state": spaces.Box(-10.0, 10.0, (len(c.state_names()),), dtype=np.float32),  # m, rad, gripper 0..1
        "prompt": spaces.Text(max_length=256, charset=PROMPT_CHARS),
    })


class TwinGymEnv(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "pick_cube", robot: str | None = None, controller: str = DEFAULT_CONTROLLER,
                 views: tuple[str, ...] | None = None, image_size: ImageSize | None = None,
                 render_mode: str | None = None):
        self.env = TwinEnv(task, robot=robot, controller=controller, views=views, image_size=image_size)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.env.task.control_hz}
        self.action_space, self.observation_space = twin_spaces(self.env)
        self._last: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        # one seed draws the whole episode; without one, gymnasium's own generator picks it
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        self._last = self.env.reset(episode_seed)
        return self._last, {"prompt": self._last["prompt"], "seed": episode_seed}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        self._last = obs
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self._last is None or not self._last["images"]:
            return None
        return next(iter(self._last["images"].values()))

    def close(self) -> None:
        self.env.close()


def gym_id(task_id: str) -> str:
    return "dostwins/" + "".join(p.capitalize() for p in task_id.split("_")) + "-v0"


def register_all() -> list[str]:
    ids = []
    for tid in task_ids():
        gid = gym_id(tid)
        if gid not in gymnasium.registry:
            gymnasium.register(id=gid, entry_point=TwinGymEnv, kwargs={"task": tid},
                               max_episode_steps=get_task(tid).horizon)
        ids.append(gid)
    return ids


register_all()
