"""Small scenes built in Python for the simulator tests."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from dostwins.scene.build import Scene
from dostwins.scene.spec import scene_from_dict


def bare_scene(robot: str, robot_calibration: str | Path | None = None, **extra) -> Scene:
    """The robot on a table with one camera and nothing else (and the robot's calibration file, if given)."""
    mount = {"name": robot} if robot_calibration is None else {"name": robot, "calibration": str(robot_calibration)}
    data = {"name": f"bare_{robot}", "robot": mount,
            "cameras": [{"name": "front", "size": [64, 48], "fovy": 55, "pos": [0.8, 0.0, 1.3],
                         "lookat": [0.0, 0.0, 0.75]}], **extra}
    return Scene(scene_from_dict(data))


T = TypeVar("T")


def wait_for(cond: Callable[[], T], timeout: float = 30.0, what: str = "condition") -> T:
    """``cond()``'s first truthy value, polled every 50 ms; an AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")

