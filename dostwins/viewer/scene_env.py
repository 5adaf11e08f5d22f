"""The twin of a scene file for live mode and teleoperation: the task that plays in that scene (a registered
task whose scene file it is), else a task-less twin of the scene (no success, no prompt; every camera of the
scene and the robot's as views)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..env import TwinEnv
    from ..tasks.base import Task


def scene_task(scene: Path, robot: str | None = None) -> Task:
    from ..replay.setup import ReplayTask
    from ..robots.registry import get_robot
    from ..robots.spec import ROBOT_PREFIX
    from ..scene.spec import load_scene
    from ..tasks.base import get_task, task_ids

    for tid in task_ids():
        cls = get_task(tid)
        if cls.scene == scene.name and (robot is None or robot in cls.robots):
            return cls()
    spec = load_scene(scene)
    robot = robot or spec.robot.name
    views = [c.name for c in spec.cameras] + list(get_robot(robot).wrist_cameras)
    attrs = {"id": f"scene:{spec.name}", "scene": str(scene), "robots": (robot,),
             "views": tuple(dict.fromkeys(v.removeprefix(ROBOT_PREFIX) for v in views)), "horizon": 10 ** 9}
    return type("SceneTask", (ReplayTask,), attrs)()


def scene_env(scene: Path, **kwargs: Any) -> TwinEnv:
    """A TwinEnv of ``scene`` (kwargs: TwinEnv's: robot, controller, views, image_size, render_mode)."""
    from ..env import TwinEnv

    robot = kwargs.pop("robot", None)
    task = scene_task(scene, robot)
    return TwinEnv(task, robot=robot, scene=str(scene), **kwargs)
