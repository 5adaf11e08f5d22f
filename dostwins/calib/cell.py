"""The twin of the cell a calibration works in: a scene with the robot, its controller calibration applied.

``--scene`` names a scene file (a name under ``assets/scenes/`` or a path); without one the robot stands alone
on a table (``bare_cell``), which is all the drive's dynamics need. A scene for another robot is used with the
robot replaced (:class:`~dostwins.scene.build.Scene` ``robot=``).
"""

from __future__ import annotations

from pathlib import Path

from ..robots.calibration import Calibration
from ..robots.registry import get_robot
from ..scene.build import Scene
from ..scene.spec import SceneSpec, load_scene, scene_from_dict


def scene_spec(robot: str, scene: str | Path | None = None) -> SceneSpec:
    """The scene named by ``scene`` (a name under assets/scenes/ or a .toml path), or the bare table cell."""
    get_robot(robot)  # a KeyError naming the robots if unknown
    if scene is None:
        return scene_from_dict({"name": f"cell_{robot}", "robot": {"name": robot}}, f"<bare table cell of {robot}>")
    from ..cli import _scene_path

    return load_scene(_scene_path(scene))


def cell_scene(robot: str, scene: str | Path | None = None, calibration: str | Path | Calibration | None = None
               ) -> Scene:
    """The compiled twin of the cell: ``calibration`` (a file, or a :class:`Calibration` applied in memory)
    replaces the scene's own."""
    spec = scene_spec(robot, scene)
    cal_file = calibration if isinstance(calibration, (str, Path)) else None
    sc = Scene(spec, robot=robot, calibration=cal_file)
    if isinstance(calibration, Calibration):
        if calibration.robot != robot:
            raise ValueError(f"{calibration.source}: calibrates {calibration.robot!r}, not {robot!r}")
        calibration.apply(sc.model, sc.robot)
        sc.calibration = calibration
    return sc
