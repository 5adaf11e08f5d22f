"""A twin scene as data: robot, fixtures, objects, cameras, lights and per-episode randomization.

Scenes are TOML files under ``assets/scenes/`` (or the same structure built in Python). Units are metres,
kilograms, radians; positions are in the world frame (z up, the table top at ``table.height``)::

    name = "pick_cube"
    [table]
    size = [0.8, 1.0]              # x, y extent
    height = 0.75
    [robot]
    name = "panda"                 # from the robot registry; base pose defaults to the robot's own offset
    calibration = "panda_drive.toml"   # optional controller calibration (dostwins.robots.calibration)
    [robot.cameras.wrist]          # optional: a camera the robot carries, by view name or model camera name
    calibration = "wrist.toml"     # same fields as a scene camera's calibration; pose in the mount body's frame
    [[objects]]
    name = "cube"
    shape = "box"                  # box | sphere | cylinder | capsule | ellipsoid | mesh
    size = [0.02, 0.02, 0.02]      # MuJoCo geom sizes (half-extents for boxes)
    mass = 0.05
    rgba = [0.8, 0.1, 0.1, 1]
    pos = [0.0, 0.0]               # x, y on the table (z: resting on the table) unless z is given
    # or, instead of shape/size/mesh/geoms: asset = "bunny", an imported object (assets/objects/bunny/, made by
    # `dostwins asset import`): its visual mesh, convex hulls and inertia (mass, if given, rescales it)
    [objects.randomize]
    xy = [[-0.1, -0.1], [0.1, 0.1]]   # offset range added to pos
    yaw = [-3.14, 3.14]
    rgba = [[0.8, 0.1, 0.1, 1], [0.1, 0.6, 0.1, 1]]   # one is drawn per episode
    [[cameras]]
    name = "front"
    size = [224, 224]              # width, height
    fovy = 50                      # or intrinsics = [fx, fy, cx, cy] in pixels
    pos = [0.9, 0.0, 1.3]
    lookat = [0.0, 0.0, 0.75]
    [floor]
    rgba = [0.35, 0.37, 0.4, 1]    # the default
    [headlight]                    # the light at every camera (defaults shown); 0s turn it off
    ambient = [0.35, 0.35, 0.35]
    diffuse = [0.4, 0.4, 0.4]
    specular = [0.5, 0.5, 0.5]     # mesh renders only (splats have no highlights)
    [randomize]
    light = 0.2                    # relative jitter of light intensity
    camera_pos = 0.01              # metres of camera position jitter (std)
    camera_rot = 0.01              # radians of camera orientation jitter (std)

File paths: calibration files (``cameras[].calibration``, ``robot.calibration``, ``robot.cameras.*.calibration``,
``appearance``) and background photos (``cameras[].background``) are looked up relative to the scene file's
folder, then relative to the repository root (so ``"calibration/panda/menagerie.toml"`` works from any scene); a
scene built in Python has the working directory as its folder. Mesh and splat files are relative to ``assets/``
(or absolute).

Green screen: a world camera may name ``background = "cell_front.png"``, a photo of the real cell from that camera
(its size, as calibrated) without the robot and the objects; the twin then draws the robot and the objects over it
(``foreground = ["robot", "cube"]`` names what is drawn, default all of them: a fixture the photo shows where the
scene puts it may be left to the photo). See dostwins.render.background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

from dexvla.data.imagesize import ImageSize

from ..assets import read_toml

SHAPES = ("box", "sphere", "cylinder", "capsule", "ellipsoid", "mesh")


class SceneError(ValueError):
    """A scene file or structure that cannot be used; the message names the file and field."""


@dataclass
class Randomize:
    xy: list[list[float]] | None = None  # [[dx_lo, dy_lo], [dx_hi, dy_hi]]
    yaw: list[float] | None = None  # [lo, hi]
    rgba: list[list[float]] | None = None  # choices


@dataclass
class GeomSpec:
    shape: str
    size: list[float]
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    euler: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rgba: list[float] = field(default_factory=lambda: [0.6, 0.6, 0.6, 1.0])
    mesh: str | None = None  # file under assets/ for shape = "mesh"
    collide: bool = True
    friction: list[float] | None = None
    name: str | None = None


@dataclass
class JointSpec:
    type: str = "slide"  # slide | hinge
    axis: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    range: list[float] | None = None
    stiffness: float = 0.0
    damping: float = 0.0
    springref: float = 0.0


@dataclass
class ObjectSpec:
    """A body on the table: movable (a free joint) unless ``fixed``; one or more geoms."""

    name: str
    shape: str | None = None  # shorthand for one geom
    size: list[float] | None = None
    mesh: str | None = None
    geoms: list[GeomSpec] = field(default_factory=list)
    asset: str | None = None  # an imported object by name: assets/objects/<asset>/ (dostwins.assets.objects)
    mass: float | None = None  # total mass (spread over the geoms by volume); None = density 1000
    rgba: list[float] = field(default_factory=lambda: [0.6, 0.6, 0.6, 1.0])
    friction: list[float] = field(default_factory=lambda: [1.0, 0.005, 0.001])  # slide, torsion, roll
    solref: list[float] | None = None  # contact (timeconst, dampratio); smaller = stiffer (MuJoCo default 0.02, 1)
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0])
    euler: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    fixed: bool = False
    joint: JointSpec | None = None  # for fixed bodies that move (buttons, drawers)
    parent: str | None = None  # attach to another (fixed) object; pos is then [x, y, z] in its frame
    randomize: Randomize = field(default_factory=Randomize)


@dataclass
class SceneCamera:
    """A ``[[cameras]]`` table of a scene (or a camera the robot carries, as calibrated). ``size`` is the file's
    ``[width, height]``; in memory it is read as :attr:`image_size`."""

    name: str
    size: list[int] = field(default_factory=lambda: [224, 224])  # width, height (as in the TOML file)
    fovy: float | None = 50.0
    intrinsics: list[float] | None = None  # fx, fy, cx, cy (pixels)
    distortion: list[float] | None = None  # OpenCV's k1, k2, p1, p2[, k3...]: real frames are undistorted with it
    pos: list[float] | None = None
    lookat: list[float] | None = None
    quat: list[float] | None = None  # (w, x, y, z), instead of lookat
    up: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    body: str | None = None  # attach to a body (pose then in its frame)
    calibration: str | None = None  # TOML overriding intrinsics / pose (dostwins.scene.cameras)
    mode: str = "mesh"  # mesh (MuJoCo's renderer), splat (gaussian splats) or hybrid (both, by depth)
    background: str | None = None  # photo of the real cell without robot and objects: green screen (render/background)
    foreground: list[str] | None = None  # drawn over the background: "robot" and object names (default: all of them)

    @property
    def image_size(self) -> ImageSize:
        return ImageSize.from_wh(self.size)


RENDER_MODES = ("mesh", "splat", "hybrid")


@dataclass
class SplatSpec:
    """A 3DGS .ply bound to the world (static background) or to a body of the compiled scene."""
    path: str  # relative to assets/ (or absolute)
    body: str = "world"  # "world", an object name, or a robot body ("robot/<link>")
    frame: str = "body"  # the .ply's coordinates: "body" (the body's own frame) or "world" (captured
    #                      with the scene at its nominal layout and the robot at home)


@dataclass
class LightSpec:
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 3.0])
    dir: list[float] = field(default_factory=lambda: [0.0, 0.0, -1.0])
    diffuse: list[float] = field(default_factory=lambda: [0.7, 0.7, 0.7])
    directional: bool = True


@dataclass
class RobotCameraSpec:
    """Calibration of a camera the robot carries (``[robot.cameras.<name>]``, the name a view name such as
    ``wrist`` or the camera's name in the robot model): any calibration field, given here and/or in a
    calibration file (the file wins). Poses are in the frame of the body the camera is mounted on."""

    size: list[int] | None = None
    fovy: float | None = None
    intrinsics: list[float] | None = None
    distortion: list[float] | None = None
    pos: list[float] | None = None
    quat: list[float] | None = None
    lookat: list[float] | None = None
    up: list[float] | None = None
    calibration: str | None = None


@dataclass
class RobotMount:
    name: str = "panda"
    pos: list[float] | None = None  # base position; default: the robot's offset from the table centre
    yaw: float | None = None
    calibration: str | None = None
    cameras: dict[str, RobotCameraSpec] = field(default_factory=dict)


@dataclass
class FloorSpec:
    rgba: list[float] = field(default_factory=lambda: [0.35, 0.37, 0.4, 1.0])


@dataclass
class HeadlightSpec:
    """MuJoCo's headlight: a light at every camera, on top of the scene's lights."""

    ambient: list[float] = field(default_factory=lambda: [0.35, 0.35, 0.35])
    diffuse: list[float] = field(default_factory=lambda: [0.4, 0.4, 0.4])
    specular: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])


@dataclass
class TableSpec:
    size: list[float] = field(default_factory=lambda: [0.8, 1.0])
    height: float = 0.75
    rgba: list[float] = field(default_factory=lambda: [0.55, 0.42, 0.3, 1.0])
    friction: list[float] = field(default_factory=lambda: [1.0, 0.005, 0.0001])


@dataclass
class SceneRandomize:
    light: float = 0.0
    camera_pos: float = 0.0
    camera_rot: float = 0.0
    table_rgba: list[list[float]] | None = None
    min_separation: float = 0.0  # movable objects' centres at least this far apart (xy), by rejection


@dataclass
class SceneSpec:
    name: str
    robot: RobotMount = field(default_factory=RobotMount)
    table: TableSpec = field(default_factory=TableSpec)
    objects: list[ObjectSpec] = field(default_factory=list)
    cameras: list[SceneCamera] = field(default_factory=list)
    lights: list[LightSpec] = field(default_factory=lambda: [LightSpec()])
    randomize: SceneRandomize = field(default_factory=SceneRandomize)
    splats: list[SplatSpec] = field(default_factory=list)
    floor: FloorSpec = field(default_factory=FloorSpec)
    headlight: HeadlightSpec = field(default_factory=HeadlightSpec)
    timestep: float = 0.002
    appearance: str | None = None  # appearance calibration file: colour per camera, light scales (scene/appearance)
    source: str = "<python>"
    folder: str | None = None  # the scene file's folder (set by load_scene): where relative paths are looked up

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"scene {self.name!r} has no object {name!r}")


# ------------------------------------------------------------------------------------------------ loading
_T = TypeVar("_T")


def _build(cls: type[_T], data: Any, where: str) -> _T:
    """A dataclass from a dict, refusing unknown keys and obviously wrong types (message names the field)."""
    if not isinstance(data, dict):
        raise SceneError(f"{where}: expected a table, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, val in data.items():
        if key not in known:
            raise SceneError(f"{where}.{key}: unknown field (fields: {', '.join(known)})")
        sub = _SUBTYPES.get((cls.__name__, key))
        by_name = _NAMED_TABLES.get((cls.__name__, key))
        if by_name is not None:
            if not isinstance(val, dict):
                raise SceneError(f"{where}.{key}: expected tables by name ({by_name[1]} in TOML), "
                                 f"got {type(val).__name__}")
            val = {name: _build(by_name[0], v, f"{where}.{key}.{name}") for name, v in val.items()}
        elif sub is not None:
            if isinstance(val, list) and key in ("objects", "cameras", "lights", "geoms", "splats"):
                val = [_build(sub, v, f"{where}.{key}[{i}]") for i, v in enumerate(val)]
            else:
                val = _build(sub, val, f"{where}.{key}")
        kwargs[key] = val
    try:
        obj = cls(**kwargs)
    except TypeError as e:
        raise SceneError(f"{where}: {e}") from None
    return obj


_SUBTYPES = {
    ("SceneSpec", "robot"): RobotMount, ("SceneSpec", "table"): TableSpec, ("SceneSpec", "objects"): ObjectSpec,
    ("SceneSpec", "cameras"): SceneCamera, ("SceneSpec", "lights"): LightSpec,
    ("SceneSpec", "randomize"): SceneRandomize, ("SceneSpec", "splats"): SplatSpec, ("ObjectSpec", "geoms"): GeomSpec,
    ("ObjectSpec", "randomize"): Randomize, ("ObjectSpec", "joint"): JointSpec, ("SceneSpec", "floor"): FloorSpec,
    ("SceneSpec", "headlight"): HeadlightSpec,
}
_NAMED_TABLES = {("RobotMount", "cameras"): (RobotCameraSpec, "[robot.cameras.<name>]")}  # {name: table} fields


def _vec(v: Any, n: int | tuple[int, ...], where: str) -> None:
    ok_len = (n,) if isinstance(n, int) else n
    if not (isinstance(v, list) and len(v) in ok_len and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in v)):
        raise SceneError(f"{where}: expected {' or '.join(map(str, ok_len))} numbers, got {v!r}")


def _colour(v: Any, n: int, where: str) -> None:
    _vec(v, n, where)
    if not all(0 <= x <= 1 for x in v):
        raise SceneError(f"{where}: expected {n} numbers in [0, 1], got {v!r}")


def _num(v: Any, where: str, lo: float = -math.inf, hi: float = math.inf, strict_lo: bool = False) -> None:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v <= hi
    ok = ok and (v > lo if strict_lo else v >= lo)
    if not ok:
        raise SceneError(f"{where}: expected a number in {'(' if strict_lo else '['}{lo}, {hi}], got {v!r}")


def _list_of(v: Any, where: str) -> list:
    if not isinstance(v, list):
        raise SceneError(f"{where}: expected a list ([[...]] tables in TOML), got {type(v).__name__}")
    return v


def check_camera(c: SceneCamera, at: str) -> None:
    """The checks a camera passes, from a scene or from a calibration file."""
    if not isinstance(c.name, str) or not c.name or c.name.startswith("robot/"):
        raise SceneError(f"{at}.name: must be a non-empty string not starting with 'robot/' (a camera the robot "
                         f"carries is calibrated under [robot.cameras.<name>])")
    if c.calibration is not None and not isinstance(c.calibration, str):
        raise SceneError(f"{at}.calibration: must be a file path")
    if not (isinstance(c.size, list) and len(c.size) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                  and 8 <= x <= 4096 for x in c.size)):
        raise SceneError(f"{at}.size: expected [width, height] in pixels (8..4096), got {c.size!r}")
    if c.intrinsics is not None:
        _vec(c.intrinsics, 4, f"{at}.intrinsics")
        if c.intrinsics[0] <= 0 or c.intrinsics[1] <= 0:
            raise SceneError(f"{at}.intrinsics: fx and fy must be > 0")
    else:
        _num(c.fovy, f"{at}.fovy", 1, 170)
    if c.distortion is not None:  # OpenCV's coefficient counts; the twin renders pinhole (dostwins.calib.undistort)
        _vec(c.distortion, (4, 5, 8, 12, 14), f"{at}.distortion")
    if c.body is None and c.pos is None and c.calibration is None:
        raise SceneError(f"{at}: a world camera needs pos (and lookat or quat)")
    if c.body is not None and not isinstance(c.body, str):
        raise SceneError(f"{at}.body: must be a body name")
    if c.pos is not None:
        _vec(c.pos, 3, f"{at}.pos")
    if c.lookat is not None:
        _vec(c.lookat, 3, f"{at}.lookat")
        if c.pos is not None and math.dist(c.pos, c.lookat) < 1e-6:
            raise SceneError(f"{at}.lookat: equals pos (no view direction)")
    if c.quat is not None:
        _vec(c.quat, 4, f"{at}.quat")
        if math.hypot(*c.quat) < 1e-9:
            raise SceneError(f"{at}.quat: zero quaternion")
    _vec(c.up, 3, f"{at}.up")
    if c.mode not in RENDER_MODES:
        raise SceneError(f"{at}.mode: {c.mode!r} is not one of {', '.join(RENDER_MODES)}")
    if c.background is not None and not (isinstance(c.background, str) and c.background):
        raise SceneError(f"{at}.background: must be an image file path")
    if c.foreground is not None:
        if c.background is None:
            raise SceneError(f"{at}.foreground: only a camera with a background has one")
        if not (isinstance(c.foreground, list) and c.foreground and all(isinstance(x, str) for x in c.foreground)):
            raise SceneError(f"{at}.foreground: expected a list of names (\"robot\", object names), "
                             f"got {c.foreground!r}")


def check_robot_camera(name: str, rc: RobotCameraSpec, at: str) -> None:
    """The checks a robot camera's calibration passes in a scene (its name is checked against the robot when
    the scene is built)."""
    if not isinstance(name, str) or not name or name.startswith("robot/"):
        raise SceneError(f"{at}: name the camera as a view (wrist) or as in the robot model, without 'robot/'")
    if rc.quat is not None and rc.lookat is not None:
        raise SceneError(f"{at}: give quat or lookat, not both")
    as_camera = SceneCamera(name=name, size=[224, 224] if rc.size is None else rc.size,
                           fovy=50.0 if rc.fovy is None else rc.fovy, intrinsics=rc.intrinsics,
                           distortion=rc.distortion, pos=rc.pos,
                           quat=rc.quat, lookat=rc.lookat, up=[0.0, 0.0, 1.0] if rc.up is None else rc.up,
                           body="<robot>", calibration=rc.calibration)
    check_camera(as_camera, at)


def check_scene(s: SceneSpec) -> SceneSpec:
    """Raise SceneError naming the field for anything that would not compile or make sense. Shorthand
    objects (``shape``/``size``) are expanded into ``geoms``; checking twice is harmless."""
    w = s.source
    if not isinstance(s.name, str) or not s.name:
        raise SceneError(f"{w}: name must be a non-empty string")
    _num(s.timestep, f"{w}: timestep", 0, 0.01, strict_lo=True)
    _vec(s.table.size, 2, f"{w}: table.size")
    _num(s.table.height, f"{w}: table.height", 0, 2, strict_lo=True)
    _vec(s.table.rgba, 4, f"{w}: table.rgba")
    _vec(s.table.friction, 3, f"{w}: table.friction")
    if not isinstance(s.robot.name, str):
        raise SceneError(f"{w}: robot.name must be a string")
    if s.robot.pos is not None:
        _vec(s.robot.pos, 3, f"{w}: robot.pos")
    if s.robot.yaw is not None:
        _num(s.robot.yaw, f"{w}: robot.yaw")
    if s.robot.calibration is not None and not isinstance(s.robot.calibration, str):
        raise SceneError(f"{w}: robot.calibration must be a file path")
    if not isinstance(s.robot.cameras, dict):
        raise SceneError(f"{w}: robot.cameras: expected tables by name ([robot.cameras.<name>])")
    for key, rc in s.robot.cameras.items():
        check_robot_camera(key, rc, f"{w}: robot.cameras.{key}")
    _colour(s.floor.rgba, 4, f"{w}: floor.rgba")
    for k in ("ambient", "diffuse", "specular"):
        _colour(getattr(s.headlight, k), 3, f"{w}: headlight.{k}")
    names: set[str] = set()
    fixed: set[str] = set()
    for i, o in enumerate(_list_of(s.objects, f"{w}: objects")):
        at = f"{w}: objects[{i}]"
        if not isinstance(o.name, str) or not o.name or "/" in o.name:
            raise SceneError(f"{at}.name: must be a non-empty string without '/'")
        if o.name in names:
            raise SceneError(f"{at}.name: {o.name!r} is used twice")
        if o.asset is not None:
            _check_asset(o, at)
        elif o.shape is not None:
            if o.geoms:
                raise SceneError(f"{at}: give either shape/size or geoms, not both")
            o.geoms = [GeomSpec(shape=o.shape, size=o.size or [], mesh=o.mesh, rgba=o.rgba, friction=o.friction)]
            o.shape = o.size = o.mesh = None
        if not o.geoms and o.asset is None:
            raise SceneError(f"{at}: needs shape/size, geoms or asset")
        geom_names = set()
        for j, g in enumerate(_list_of(o.geoms, f"{at}.geoms")):
            gat = f"{at}.geoms[{j}]"
            if g.shape not in SHAPES:
                raise SceneError(f"{gat}.shape: {g.shape!r} is not one of {', '.join(SHAPES)}")
            if g.shape == "mesh":
                if not isinstance(g.mesh, str):
                    raise SceneError(f"{gat}.mesh: a mesh shape needs a mesh file")
            else:
                n = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2, "ellipsoid": 3}[g.shape]
                _vec(g.size, n, f"{gat}.size")
                if any(x <= 0 for x in g.size):
                    raise SceneError(f"{gat}.size: sizes must be > 0")
            _vec(g.pos, 3, f"{gat}.pos")
            _vec(g.euler, 3, f"{gat}.euler")
            _vec(g.rgba, 4, f"{gat}.rgba")
            if g.friction is not None:
                _vec(g.friction, 3, f"{gat}.friction")
            if g.name is not None:
                if not isinstance(g.name, str) or g.name in geom_names:
                    raise SceneError(f"{gat}.name: {g.name!r} is not a new name within the object")
                geom_names.add(g.name)
        _vec(o.pos, (2, 3), f"{at}.pos")
        _vec(o.euler, 3, f"{at}.euler")
        _vec(o.rgba, 4, f"{at}.rgba")
        _vec(o.friction, 3, f"{at}.friction")
        if o.solref is not None:
            _vec(o.solref, 2, f"{at}.solref")
        if o.mass is not None:
            _num(o.mass, f"{at}.mass", 0, strict_lo=True)
        if o.parent is not None:
            if o.parent not in fixed:
                raise SceneError(f"{at}.parent: {o.parent!r} is not a fixed object listed before it")
            if not o.fixed or len(o.pos) != 3:
                raise SceneError(f"{at}: an attached object is fixed and gives pos = [x, y, z] in its parent's frame")
        if o.joint is not None:
            j = o.joint
            if not o.fixed:
                raise SceneError(f"{at}.joint: only fixed bodies take a joint (movable ones are free)")
            if j.type not in ("slide", "hinge"):
                raise SceneError(f"{at}.joint.type: must be slide or hinge")
            _vec(j.axis, 3, f"{at}.joint.axis")
            if math.hypot(*j.axis) < 1e-9:
                raise SceneError(f"{at}.joint.axis: zero axis")
            if j.range is not None:
                _vec(j.range, 2, f"{at}.joint.range")
                if j.range[0] >= j.range[1]:
                    raise SceneError(f"{at}.joint.range: expected [lo, hi] with lo < hi")
            for k in ("stiffness", "damping"):
                _num(getattr(j, k), f"{at}.joint.{k}", 0)
            _num(j.springref, f"{at}.joint.springref")
        r = o.randomize
        if r.xy is not None:
            if not (isinstance(r.xy, list) and len(r.xy) == 2):
                raise SceneError(f"{at}.randomize.xy: expected [[dx_lo, dy_lo], [dx_hi, dy_hi]]")
            for k in range(2):
                _vec(r.xy[k], 2, f"{at}.randomize.xy[{k}]")
        if r.yaw is not None:
            _vec(r.yaw, 2, f"{at}.randomize.yaw")
        if r.rgba is not None:
            for k, c in enumerate(_list_of(r.rgba, f"{at}.randomize.rgba")):
                _vec(c, 4, f"{at}.randomize.rgba[{k}]")
        names.add(o.name)
        if o.fixed:
            fixed.add(o.name)
    cams = set()
    for i, c in enumerate(_list_of(s.cameras, f"{w}: cameras")):
        at = f"{w}: cameras[{i}]"
        check_camera(c, at)
        for f in c.foreground or []:
            if f != "robot" and f not in names:
                raise SceneError(f"{at}.foreground: {f!r} is neither \"robot\" nor an object of the scene")
        if c.name in cams:
            raise SceneError(f"{at}.name: {c.name!r} is used twice")
        cams.add(c.name)
    for i, light in enumerate(_list_of(s.lights, f"{w}: lights")):
        for k in ("pos", "dir", "diffuse"):
            _vec(getattr(light, k), 3, f"{w}: lights[{i}].{k}")
    for i, sp in enumerate(_list_of(s.splats, f"{w}: splats")):
        at = f"{w}: splats[{i}]"
        if not isinstance(sp.path, str) or not sp.path.endswith(".ply"):
            raise SceneError(f"{at}.path: expected a .ply file, got {sp.path!r}")
        if not isinstance(sp.body, str) or not sp.body:
            raise SceneError(f"{at}.body: expected 'world', an object name or 'robot/<body>'")
        if sp.body != "world" and not sp.body.startswith("robot/") and sp.body not in names:
            raise SceneError(f"{at}.body: {sp.body!r} is not 'world', an object of the scene or 'robot/<body>'")
        if sp.frame not in ("body", "world"):
            raise SceneError(f"{at}.frame: must be 'body' or 'world', got {sp.frame!r}")
    if s.appearance is not None and not (isinstance(s.appearance, str) and s.appearance):
        raise SceneError(f"{w}: appearance: must be a file path (an appearance calibration file)")
    r = s.randomize
    for k in ("light", "camera_pos", "camera_rot", "min_separation"):
        _num(getattr(r, k), f"{w}: randomize.{k}", 0)
    if r.table_rgba is not None:
        for k, c in enumerate(_list_of(r.table_rgba, f"{w}: randomize.table_rgba")):
            _vec(c, 4, f"{w}: randomize.table_rgba[{k}]")
    return s


def _check_asset(o: ObjectSpec, at: str) -> None:
    """An ``asset = "<name>"`` object: the imported object's folder exists and nothing else gives its shape."""
    from ..assets.objects import ObjectAssetError, load_object

    if o.shape is not None or o.geoms or o.mesh is not None or o.size is not None:
        raise SceneError(f"{at}: an asset object takes its shape from the asset; give no shape, size, mesh or geoms")
    try:
        load_object(o.asset)
    except ObjectAssetError as e:
        raise SceneError(f"{at}.asset: {e}") from None


def scene_from_dict(data: dict[str, Any], source: str = "<python>", folder: str | Path | None = None) -> SceneSpec:
    """A checked scene from its TOML structure; ``source`` names it in errors, ``folder`` is where its relative
    file paths are looked up first (default: the working directory when the scene is built)."""
    spec = _build(SceneSpec, {**data, "source": source, "folder": None if folder is None else str(folder)}, source)
    return check_scene(spec)


def load_scene(path: str | Path) -> SceneSpec:
    path = Path(path)
    return scene_from_dict(read_toml(path, SceneError, "scene file"), str(path), folder=path.resolve().parent)
