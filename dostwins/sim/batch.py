"""A batch of twins of one task stepped together on a physics backend (``mujoco`` or ``mjwarp``).

    batch = TwinBatch("pick_cube", worlds=64, backend="mjwarp", controller="joint")
    obs = batch.reset({0: 11, 1: 12})                  # world -> seed: {world: observation}
    out = batch.step({0: a0, 1: a1})                   # world -> action: {world: (obs, reward, terminated,
                                                       #                            truncated, info)}

Each world is a :class:`dostwins.env.TwinEnv` (``batch.worlds[i]``): its controller, task, expert and host
``MjData`` work as in a lone twin, and a lone twin's episode with a seed is the batch's world's episode with that
seed (the ``mujoco`` backend bit for bit; ``mjwarp`` to float32). Worlds reset on the host and are loaded into the
backend; worlds not in a step's actions are left out of its bookkeeping (with ``mjwarp`` their physics still
runs). One renderer, shared, draws every world's cameras from that world's state and layout.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..env import TwinEnv
from .layout import copy_layout
from .options import DEFAULT_BACKEND, check_backend
from .physics import MujocoPhysics, Physics

StepResult = tuple[dict[str, Any], float, bool, bool, dict[str, Any]]


def make_physics(backend: str, worlds: list[TwinEnv], device: str | None = None) -> Physics:
    """The physics of ``worlds`` on ``backend`` (one of :data:`BACKENDS`)."""
    check_backend(backend, len(worlds), "make_physics")
    if backend == "mujoco":
        if device not in (None, "cpu"):
            raise ValueError(f"the mujoco backend runs on the CPU, not on {device!r}")
        return MujocoPhysics(worlds)
    from .mjwarp import WarpPhysics

    return WarpPhysics(worlds, device=device)


class TwinBatch:
    def __init__(self, task: str, worlds: int, backend: str = DEFAULT_BACKEND, device: str | None = None,
                 render: bool = True, **env_kwargs: Any):
        """``worlds`` twins of ``task`` built with ``env_kwargs`` (those of :class:`TwinEnv`: robot, controller,
        views, image_size, calibration, depth, scene, render_mode, render_device). ``calibration`` may be a list
        of one controller calibration file per world: each world then has its own drive (gains, damping,
        armature, friction, delay)."""
        check_backend(backend, worlds, "TwinBatch")
        cal = env_kwargs.get("calibration")
        if isinstance(cal, (list, tuple)):  # one calibration file per world (a drive per world)
            if len(cal) != worlds:
                raise ValueError(f"TwinBatch.calibration: {len(cal)} files for {worlds} worlds")
            self.worlds = [TwinEnv(task, render=False, **{**env_kwargs, "calibration": c}) for c in cal]
            env_kwargs = {**env_kwargs, "calibration": cal[0]}
        else:
            proto = TwinEnv(task, render=False, **env_kwargs)
            self.worlds: list[TwinEnv] = [proto] + [copy.deepcopy(proto) for _ in range(worlds - 1)]
        # one renderer for all worlds: each world's layout is copied into its model before drawing
        self.viewer = TwinEnv(task, render=True, **env_kwargs) if render else None
        if self.viewer is not None:
            for w in self.worlds:
                w.depth = self.viewer.depth
        self.backend = backend
        self.physics = make_physics(backend, self.worlds, device)

    @property
    def nworld(self) -> int:
        return len(self.worlds)

    def observation(self, i: int) -> dict[str, Any]:
        w = self.worlds[i]
        if self.viewer is None:
            return w.observation()
        copy_layout(w.model, self.viewer.model)
        return w.observation(self.viewer.renderer)

    def reset(self, seeds: Mapping[int, int | None]) -> dict[int, dict[str, Any]]:
        """Reset worlds (world -> episode seed); their first observations."""
        for i, seed in seeds.items():
            self.worlds[i].reset(seed=seed)
        self.physics.load(list(seeds))
        return {i: self.observation(i) for i in seeds}

    def step(self, actions: Mapping[int, np.ndarray]) -> dict[int, StepResult]:
        """One control step of the worlds given actions (world -> action)."""
        ids = list(actions)
        if not ids:
            return {}
        self.physics.issue({i: self.worlds[i].begin_step(a) for i, a in actions.items()})
        first = self.worlds[ids[0]]
        for n in first.physics_chunks():
            self.physics.advance(n, ids)
            self.physics.sync(ids)
            if first.task.sample_hz:
                for i in ids:
                    self.worlds[i].task.on_sample(self.worlds[i])
        out = {}
        for i in ids:
            _none, reward, terminated, truncated, info = self.worlds[i].end_step(observe=False)
            out[i] = (self.observation(i), reward, terminated, truncated, info)
        return out

    def close(self) -> None:
        self.physics.close()
        if self.viewer is not None:
            self.viewer.close()
