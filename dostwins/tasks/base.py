"""Tasks: a scene plus prompts, a reset distribution, a success predicate, progress metrics and an expert.

    @register_task
    class PickCube(Task):
        id = "pick_cube"
        scene = "pick_cube.toml"
        ...

Success and progress are computed from simulator state alone (object and robot poses, joint positions),
never from what the expert did, so they judge any policy the same way.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

if TYPE_CHECKING:
    from ..env import TwinEnv
    from .device_checks import DeviceCheck
    from .expert import Expert

_TASKS: dict[str, type[Task]] = {}


class Task:
    id: ClassVar[str]
    scene: ClassVar[str]  # scene file under assets/scenes/
    description: ClassVar[str] = ""
    robots: ClassVar[tuple[str, ...]] = ("panda", "ur5e", "widowx")
    views: ClassVar[tuple[str, ...]] = ("front", "wrist")  # scene cameras, or the robot's wrist views
    control_hz: ClassVar[float] = 10.0
    horizon: ClassVar[int] = 120  # control steps
    prompts: ClassVar[tuple[str, ...]] = ()
    needs_memory: ClassVar[bool] = False
    sample_hz: ClassVar[float | None] = None  # call on_sample this often within a control step (fast events)

    def __init__(self) -> None:
        self.vars: dict[str, Any] = {}  # what reset drew (colours, order, ...): part of the prompt

    # ---- episode
    def reset(self, env: TwinEnv, rng: np.random.Generator) -> None:
        """Draw this episode's layout and variables (the robot is already home)."""
        env.scene.reset(env.data, rng)

    def prompt(self, rng: np.random.Generator) -> str:
        template = self.prompts[int(rng.integers(len(self.prompts)))]
        return template.format(**self.vars)

    def success(self, env: TwinEnv) -> bool:
        raise NotImplementedError

    def progress(self, env: TwinEnv) -> dict[str, float]:
        """Partial-progress metrics in [0, 1] (each 1 when that stage is done)."""
        return {}

    def device_check(self, env: TwinEnv) -> DeviceCheck | None:
        """This task's success and progress as a Warp kernel (:mod:`dostwins.tasks.device_checks`) for ``env``'s
        scene, or None when only the host judges it."""
        return None

    def on_step(self, env: TwinEnv) -> None:
        """Called after every control step (tasks that track events, such as button presses)."""

    def on_sample(self, env: TwinEnv) -> None:
        """Called ``sample_hz`` times a second during physics (when ``sample_hz`` is set)."""

    def internal_state(self) -> dict | None:
        """What the task tracks during an episode beyond the simulator (for exact replay)."""
        return None

    def set_internal_state(self, state: dict | None) -> None:
        pass

    def expert(self, env: TwinEnv) -> Expert:
        raise NotImplementedError

    # ---- helpers for subclasses
    @staticmethod
    def lifted(env: TwinEnv, name: str, height: float) -> bool:
        return float(env.scene.object_pose(env.data, name)[0][2]) > env.scene.objects[name].rest_z + height


def register_task(cls: type[Task]) -> type[Task]:
    if cls.id in _TASKS:
        raise ValueError(f"task {cls.id!r} is registered twice")
    _TASKS[cls.id] = cls
    return cls


def _load() -> None:
    from . import library  # noqa: F401  (registers the shipped tasks)


def get_task(task_id: str) -> type[Task]:
    _load()
    try:
        return _TASKS[task_id]
    except KeyError:
        raise KeyError(f"no task {task_id!r}; tasks are {', '.join(sorted(_TASKS))}") from None


def task_ids() -> list[str]:
    _load()
    return sorted(_TASKS)
