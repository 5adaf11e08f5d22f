"""Robots imported from URDF (``dostwins robot import``): every ``assets/robots/<name>/robot.toml`` registered as a
:class:`RobotSpec` whose model is the ``robot.xml`` beside it (written by :mod:`dostwins.assets.urdf_import`)."""

from __future__ import annotations

from pathlib import Path

import mujoco

from ..assets import REPO_ASSETS, AssetError, read_toml
from .spec import ArmSpec, GripperSpec, RobotSpec


def imported_robot(folder: Path) -> RobotSpec:
    """The robot of an imported folder (an :class:`AssetError` naming the file when it is malformed)."""
    meta = read_toml(folder / "robot.toml", AssetError, "imported robot file")
    xml = folder / "robot.xml"
    try:
        fingers = tuple(meta["fingers"])
        arm = ArmSpec(name="arm", joints=tuple(meta["arm_joints"]), actuators=tuple(meta["arm_joints"]),
                      ee_site="tcp",
                      gripper=GripperSpec(actuators=(fingers[0],), open_ctrl=(float(meta["open"][0]),),
                                          closed_ctrl=(float(meta["closed"][0]),), finger_joints=fingers,
                                          finger_open=tuple(meta["open"]), finger_closed=tuple(meta["closed"])),
                      home=tuple(float(x) for x in meta["home"]))
        return RobotSpec(name=str(meta["name"]), description=f"imported from {meta['source']}",
                         source=str(meta["source"]), arms=(arm,), build=lambda: mujoco.MjSpec.from_file(str(xml)),
                         base_offset=tuple(meta.get("base_offset", (-0.5, 0.0, 0.0))),
                         notes=f"dostwins robot import: {folder}")
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise AssetError(f"{folder / 'robot.toml'}: missing or malformed field {e}") from None


def imported_robots(root: Path | None = None) -> list[RobotSpec]:
    root = REPO_ASSETS / "robots" if root is None else root
    if not root.is_dir():
        return []
    return [imported_robot(p) for p in sorted(root.iterdir()) if (p / "robot.toml").is_file()]
