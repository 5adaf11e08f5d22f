"""Small scenes built in Python for the simulator tests."""

from __future__ import annotations

from pathlib import Path

from dostwins.scene.build import Scene
from dostwins.scene.spec import scene_from_dict


def bare_scene(robot: str, robot_calibration: str | Path | None = None, **extra) -> Scene:
    """The robot on a table with one camera and nothing else (and the robot's calibration file, if given)."""
    mount = {"name": robot} if robot_calibration is None else {"name": robot, "calibration": str(robot_calibration)}
    data = {"name": f"bare_{robot}", "robot": mount,
            "cameras": [{"name": "front", "size": [64, 48], "fovy": 55, "pos": [0.8, 0.0, 1.3],
                         "lookat": [0.0, 0.0, 0.75]}], **extra}
    return Scene(scene_from_dict(data))
