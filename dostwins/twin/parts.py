"""The parts ``dostwins twin new`` builds a scene from, read and checked before anything is written.

- Objects: ``[NAME=]ASSET[@X,Y[,YAW]]``, an imported object (``assets/objects/ASSET/``, made by ``dostwins asset
  import``) by name; NAME is its name in the scene (default the asset's; a repeat gets ``_2``, ``_3``); X, Y on the
  table in metres (world frame, the table's centre at the origin), YAW in radians. Objects without a position are
  laid out by :func:`default_layout`.
- Cameras: camera calibration files (``dostwins calibrate camera --out``; the camera is named by the file's stem, or
  ``NAME=FILE``) and/or a ``cameras.toml`` that names them, one table per camera::

      [front]                        # a fixed camera of the cell: a [[cameras]] table of the scene
      calibration = "front.toml"     # relative to cameras.toml's folder
      mode = "splat"                 # optional: mesh | splat | hybrid
      background = "front_empty.png" # optional green-screen photo
      [wrist]                        # a camera the robot carries (a view name or its model name)
      calibration = "wrist.toml"

  A camera the robot carries goes under ``[robot.cameras.<name>]``, any other is a fixed camera and needs a pose in
  its file (hand-eye: ``--robot-states``) in the scene's world frame (``--scene``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..assets import read_toml
from ..assets.objects import ObjectAsset, load_object
from ..robots.spec import ROBOT_PREFIX, RobotSpec
from ..scene.cameras import CALIBRATION_FIELDS, read_camera_calibration
from ..scene.spec import RENDER_MODES, SceneError

LAYOUT_SPACING = 0.12  # metres between objects of the default layout (a row across the table, in front of the robot)
CAMERA_TABLE_FIELDS = ("calibration", "mode", "background")


@dataclass
class PlacedObject:
    name: str
    asset: ObjectAsset
    pos: list[float] | None  # x, y (None: the default layout)
    yaw: float
    placed_by: str = "--objects"


@dataclass
class CameraPart:
    name: str  # as the scene names it: a fixed camera's name, or the robot camera's key (wrist)
    calibration: Path
    fields: dict  # the calibration file's fields
    robot: bool  # a camera the robot carries
    mode: str | None = None
    background: Path | None = None
    listed_in: Path | None = None  # the cameras.toml that named it


def parse_object(arg: str, taken: set[str]) -> PlacedObject:
    """One ``--objects`` item (see the module docstring); ``taken`` holds the names used so far."""
    name = None
    rest = arg
    if "=" in rest:
        name, rest = rest.split("=", 1)
    where = None
    if "@" in rest:
        rest, where = rest.split("@", 1)
    asset = load_object(rest)  # ObjectAssetError (a ValueError) naming what exists and how to import one
    pos, yaw = None, 0.0
    if where is not None:
        try:
            nums = [float(x) for x in where.split(",")]
        except ValueError:
            nums = []
        if len(nums) not in (2, 3):
            raise ValueError(f"--objects {arg}: expected [NAME=]ASSET[@X,Y[,YAW]] (metres, radians), got @{where}")
        pos, yaw = nums[:2], (nums[2] if len(nums) == 3 else 0.0)
    if name is None:
        name, k = rest, 2
        while name in taken:
            name, k = f"{rest}_{k}", k + 1
    elif not name or "/" in name or name in taken:
        raise ValueError(f"--objects {arg}: object name {name!r} is empty, has a '/' or is used twice")
    taken.add(name)
    return PlacedObject(name, asset, pos, yaw)


def default_layout(objects: list[PlacedObject], table_size: list[float]) -> None:
    """Objects without a position in a row across the table (along y) through its centre, ``LAYOUT_SPACING``
    apart, centred; refused when the row is wider than the table."""
    free = [o for o in objects if o.pos is None]
    width = (len(free) - 1) * LAYOUT_SPACING
    if free and width > table_size[1] - 0.1:
        raise ValueError(f"--objects: {len(free)} objects without a position do not fit in a row across the "
                         f"{table_size[1]} m table; give positions (ASSET@X,Y)")
    for i, o in enumerate(free):
        o.pos = [0.0, round(i * LAYOUT_SPACING - width / 2, 4)]
        o.placed_by = f"default layout (a row across the table, {LAYOUT_SPACING} m apart)"


def robot_camera_key(robot: RobotSpec, name: str) -> bool:
    """Whether ``name`` is a camera the robot carries (a view name such as ``wrist``, or a camera of its model)."""
    name = name[len(ROBOT_PREFIX):] if name.startswith(ROBOT_PREFIX) else name
    if name in robot.wrist_cameras or any(m.name == name for m in robot.cameras):
        return True
    return robot.build().camera(name) is not None


def _base_frame_pose(path: Path) -> str | None:
    """What ``<stem>.fit.json`` beside a calibration file says when a fixed camera's pose was written in the robot's
    base frame (calibrated without --scene), else None."""
    fit = path.with_suffix(".fit.json")
    if not fit.is_file():
        return None
    try:
        he = json.loads(fit.read_text()).get("hand_eye") or {}
    except (OSError, ValueError, AttributeError):
        return None
    frame = str(he.get("frame", ""))
    return frame if "base frame" in frame else None


def _camera(name: str, path: Path, robot: RobotSpec, table: dict, listed_in: Path | None) -> CameraPart:
    where = f"{listed_in}: [{name}]" if listed_in else f"--cameras {path}"
    if not path.is_file():
        raise FileNotFoundError(f"{where}: no camera calibration file {path}")
    fields = read_camera_calibration(path, name)
    carried = robot_camera_key(robot, name)
    if not carried:
        if "pos" not in fields:
            raise ValueError(f"{path}: camera {name!r} is fixed in the cell but the file has no pose (intrinsics "
                             f"only): calibrate it with --robot-states (hand-eye), or name a camera {robot.name} "
                             f"carries ({', '.join(robot.wrist_cameras) or 'none'})")
        frame = _base_frame_pose(path)
        if frame is not None:
            raise ValueError(f"{path}: camera {name!r}'s pose is in {frame.split(' (')[0]}, not the scene's world "
                             f"frame: write the scene first without it, then `dostwins calibrate camera ... --scene "
                             f"<scene> --camera {name} --out {path}` and `dostwins twin new ... --force`")
    mode = table.get("mode")
    if mode is not None and mode not in RENDER_MODES:
        raise SceneError(f"{where}.mode: {mode!r} is not one of {', '.join(RENDER_MODES)}")
    if carried and (mode is not None or table.get("background") is not None):
        raise SceneError(f"{where}: a camera the robot carries takes no mode or background")
    bg = table.get("background")
    background = None
    if bg is not None:
        background = (listed_in.parent if listed_in else Path.cwd()) / bg
        if not background.is_file():
            raise FileNotFoundError(f"{where}.background: no file {background}")
    return CameraPart(name, path.absolute(), fields, carried, mode, background, listed_in)


def parse_cameras(args: list[str], robot: RobotSpec) -> list[CameraPart]:
    """The ``--cameras`` arguments: calibration files (``[NAME=]FILE``) and cameras.toml files."""
    out: list[CameraPart] = []
    for arg in args:
        name, _, file = arg.rpartition("=") if "=" in arg else ("", "", arg)
        path = Path(file)
        if not path.is_file():
            raise FileNotFoundError(f"--cameras {arg}: no such file")
        data = read_toml(path, SceneError, "camera file")
        if name or set(data) <= set(CALIBRATION_FIELDS):  # one camera's calibration file
            out.append(_camera(name or path.stem, path, robot, {}, None))
            continue
        for cam, table in data.items():  # a cameras.toml
            if not isinstance(table, dict):
                raise SceneError(f"{path}: {cam}: expected a table [{cam}] (calibration = \"FILE\"), or a camera "
                                 f"calibration file's fields ({', '.join(CALIBRATION_FIELDS)})")
            unknown = set(table) - set(CAMERA_TABLE_FIELDS)
            if unknown:
                raise SceneError(f"{path}: [{cam}]: unknown fields {sorted(unknown)} (fields: "
                                 f"{', '.join(CAMERA_TABLE_FIELDS)})")
            if "calibration" not in table:
                raise SceneError(f"{path}: [{cam}]: needs calibration = \"FILE\" (a camera calibration file)")
            out.append(_camera(cam, path.parent / str(table["calibration"]), robot, table, path))
    seen: set[str] = set()
    for c in out:
        if c.name in seen:
            raise ValueError(f"--cameras: camera {c.name!r} is given twice")
        seen.add(c.name)
    return out

