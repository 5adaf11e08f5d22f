"""``dostwins robot import URDF --name NAME``: a URDF robot into ``assets/robots/<name>/``, which the robot registry
loads (:mod:`dostwins.robots.imported`).

The URDF is read with yourdfpy; each mesh it names is resolved (``package://`` and relative paths, searched
upwards from the URDF's folder), loaded with trimesh and written as OBJ under ``meshes/``; links become bodies,
joints become hinge/slide joints with the URDF's limits (``mimic`` joints: equality constraints), inertials are
kept, and every actuated, non-mimic joint gets a position actuator limited to the URDF's effort. What the URDF
does not say comes from a small gripper TOML beside it (``<urdf stem>.gripper.toml``)::

    ee_link = "panda_hand"                       # the link the tool centre point is on
    tcp = [0.0, 0.0, 0.1034]                     # the tool centre point in that link's frame
    fingers = ["panda_finger_joint1"]            # the joints that open the gripper (actuated)
    open = [0.04]                                # their positions fully open
    closed = [0.0]                               # and fully closed
    home = [0.0, 0.0, 0.0, -2.2, 0.0, 2.2, 0.785]   # the arm joints (every other actuated joint, URDF order)
    kp = 400.0                                   # optional: the arm's position gain (N m / rad)
    finger_kp = 1000.0                           # optional: the fingers' gain (N / m)
    base_offset = [-0.55, 0.0, 0.0]              # optional: the base relative to the table centre

Written: ``robot.xml`` (MJCF, meshes relative to it), ``meshes/*.obj``, ``robot.toml`` (the gripper file's
fields, the arm's joints and actuators in order, the source).
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import REPO_ASSETS, read_toml
from .objects import toml_text

ROBOT_FILE = "robot.xml"
ROBOT_META = "robot.toml"
MESH_DIR = "meshes"
DEFAULT_KP = 400.0
DEFAULT_FINGER_KP = 1000.0
GRIPPER_FIELDS = ("ee_link", "tcp", "fingers", "open", "closed", "home", "kp", "finger_kp", "base_offset")


class RobotImportError(ValueError):
    """A URDF or gripper file that cannot be imported; the message names the file and element."""


def robots_root() -> Path:
    return REPO_ASSETS / "robots"


@dataclass
class RobotImportReport:
    folder: Path
    links: int
    joints: int
    arm_joints: list[str]
    fingers: list[str]
    meshes: int

    def lines(self) -> list[str]:
        return [f"robot: {self.links} links, {self.joints} moving joints; arm {', '.join(self.arm_joints)}; "
                f"gripper {', '.join(self.fingers)}", f"meshes: {self.meshes} written as OBJ",
                f"wrote {self.folder} (registered as robot {self.folder.name!r})"]


def read_gripper(path: Path) -> dict[str, Any]:
    g = read_toml(path, RobotImportError, "gripper file")
    for key in g:
        if key not in GRIPPER_FIELDS:
            raise RobotImportError(f"{path}: {key}: unknown field (fields: {', '.join(GRIPPER_FIELDS)})")
    for key in ("ee_link", "tcp", "fingers", "open", "closed", "home"):
        if key not in g:
            raise RobotImportError(f"{path}: {key}: missing")
    if not (len(g["fingers"]) == len(g["open"]) == len(g["closed"]) >= 1):
        raise RobotImportError(f"{path}: fingers, open and closed need one value per finger joint")
    if len(g["tcp"]) != 3:
        raise RobotImportError(f"{path}: tcp: expected [x, y, z]")
    return g


def import_urdf(urdf: str | Path, name: str, gripper: Path | None = None, out: Path | None = None,
                force: bool = False) -> RobotImportReport:
    import mujoco
    import trimesh
    import yourdfpy

    urdf = Path(urdf)
    if not urdf.is_file():
        raise RobotImportError(f"{urdf}: no such URDF file")
    gripper = urdf.with_name(f"{urdf.stem}.gripper.toml") if gripper is None else Path(gripper)
    if not gripper.is_file():
        raise RobotImportError(f"{gripper}: no gripper file (it names the tool link, the finger joints and the "
                               f"home pose; see `dostwins robot import --help`)")
    g = read_gripper(gripper)
    if not name or "/" in name or name.startswith("."):
        raise RobotImportError(f"--name: {name!r} must be a plain folder name")
    from ..robots.registry import shipped_robot_names

    shipped = shipped_robot_names()
    if name in shipped:  # the registry keeps the shipped robot: an import under its name would never load
        raise RobotImportError(f"--name: {name!r} is a robot the project ships ({', '.join(shipped)}): pick another "
                               f"name")
    folder = (robots_root() if out is None else Path(out)) / name
    if folder.exists() and not force:
        raise RobotImportError(f"{folder}: exists already (use --force to replace it)")
    try:
        u = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=False)
    except Exception as e:  # noqa: BLE001 - yourdfpy/lxml raise anything on a malformed file
        raise RobotImportError(f"{urdf}: cannot read the URDF: {type(e).__name__}: {e}") from None
    robot = u.robot
    handler = lambda fname: resolve_mesh(fname, urdf)  # noqa: E731
    links = {link.name: link for link in robot.links}
    joints = {j.name: j for j in robot.joints}
    children: dict[str, list[Any]] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    if g["ee_link"] not in links:
        raise RobotImportError(f"{gripper}: ee_link: no link {g['ee_link']!r} in {urdf}")
    for f in g["fingers"]:
        if f not in joints or joints[f].type not in ("prismatic", "revolute", "continuous"):
            raise RobotImportError(f"{gripper}: fingers: {f!r} is not a moving joint of {urdf}")
    moving = [j for j in robot.joints if j.type in ("revolute", "continuous", "prismatic")]
    mimics = {j.name for j in moving if j.mimic is not None}
    arm = [j.name for j in moving if j.name not in g["fingers"] and j.name not in mimics]
    if len(g["home"]) != len(arm):
        raise RobotImportError(f"{gripper}: home: {len(g['home'])} values for the {len(arm)} arm joints "
                               f"({', '.join(arm)})")

    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / MESH_DIR).mkdir(parents=True)
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.compiler.degree = False
    written: dict[tuple[str, tuple], str] = {}

    def mesh_asset(filename: str, scale: Any, where: str) -> str:
        key = (filename, tuple(np.atleast_1d(scale).tolist()) if scale is not None else ())
        if key in written:
            return written[key]
        path = Path(handler(filename))
        if not path.is_file():
            raise RobotImportError(f"{urdf}: {where}: mesh {filename!r} not found (looked for {path})")
        try:
            m = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # noqa: BLE001 - trimesh raises anything on a broken file
            raise RobotImportError(f"{urdf}: {where}: cannot read mesh {path}: {e}") from None
        if len(m.faces) == 0:
            raise RobotImportError(f"{urdf}: {where}: mesh {path} is empty")
        if scale is not None:
            m.apply_scale(np.broadcast_to(np.asarray(scale, dtype=np.float64), 3))
        mesh_name = f"m{len(written)}_{path.stem}"
        rel = f"{MESH_DIR}/{mesh_name}.obj"
        m.export(str(tmp / rel), file_type="obj", include_texture=False)
        spec.add_mesh(name=mesh_name, file=rel)
        written[key] = mesh_name
        return mesh_name

    def add_geoms(body: Any, link: Any) -> None:
        for kind, items in (("visual", link.visuals), ("collision", link.collisions)):
            for k, item in enumerate(items):
                where = f"link {link.name!r} {kind}[{k}]"
                pos, quat = _pose(item.origin)
                kw: dict[str, Any] = {"pos": pos, "quat": quat}
                if kind == "visual":
                    kw.update(group=2, contype=0, conaffinity=0, density=0)
                    rgba = getattr(getattr(item, "material", None), "color", None)
                    if rgba is not None and getattr(rgba, "rgba", None) is not None:
                        kw["rgba"] = list(rgba.rgba)
                else:
                    kw.update(group=3, density=0)
                geo = item.geometry
                if geo.mesh is not None:
                    kw.update(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_asset(geo.mesh.filename, geo.mesh.scale,
                                                                                   where))
                elif geo.box is not None:
                    kw.update(type=mujoco.mjtGeom.mjGEOM_BOX, size=np.asarray(geo.box.size) / 2)
                elif geo.cylinder is not None:
                    c = geo.cylinder
                    kw.update(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[c.radius, c.length / 2, 0])
                elif geo.sphere is not None:
                    kw.update(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[geo.sphere.radius, 0, 0])
                else:
                    raise RobotImportError(f"{urdf}: {where}: no geometry")
                body.add_geom(name=f"{link.name}/{kind}{k}", **kw)

    def add_link(parent_body: Any, link_name: str, joint: Any | None) -> None:
        link = links[link_name]
        pos, quat = _pose(joint.origin) if joint is not None else ([0, 0, 0], [1, 0, 0, 0])
        body = parent_body.add_body(name=link_name, pos=pos, quat=quat)
        if link.inertial is not None and link.inertial.mass and link.inertial.mass > 0:
            ipos, iquat = _pose(link.inertial.origin)
            body.explicitinertial = True
            body.mass = float(link.inertial.mass)
            body.ipos, body.iquat = ipos, iquat
            j = np.asarray(link.inertial.inertia, dtype=np.float64)
            body.fullinertia = [j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]]
        if joint is not None and joint.type in ("revolute", "continuous", "prismatic"):
            axis = joint.axis if joint.axis is not None else [1.0, 0.0, 0.0]
            kw: dict[str, Any] = {"axis": axis, "armature": 0.01, "damping": 1.0}
            lim = joint.limit
            if joint.type != "continuous" and lim is not None and lim.lower is not None and lim.upper is not None:
                kw.update(range=[lim.lower, lim.upper], limited=mujoco.mjtLimited.mjLIMITED_TRUE)
            body.add_joint(name=joint.name, type=mujoco.mjtJoint.mjJNT_SLIDE if joint.type == "prismatic"
                           else mujoco.mjtJoint.mjJNT_HINGE, **kw)
        add_geoms(body, link)
        if link_name == g["ee_link"]:
            body.add_site(name="tcp", pos=g["tcp"], size=[0.005, 0.005, 0.005], group=4)
        for child in children.get(link_name, []):
            add_link(body, child.child, child)

    try:
        roots = [n for n in links if all(j.child != n for j in robot.joints)]
        if len(roots) != 1:
            raise RobotImportError(f"{urdf}: expected one root link, found {roots}")
        add_link(spec.worldbody, roots[0], None)
        for j in moving:
            if j.mimic is not None:
                spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=j.name, name2=j.mimic.joint,
                                  data=[j.mimic.offset or 0.0, j.mimic.multiplier or 1.0, 0, 0, 0] + [0] * 6 + [0])
        kp, fkp = float(g.get("kp", DEFAULT_KP)), float(g.get("finger_kp", DEFAULT_FINGER_KP))
        for jn in arm + list(g["fingers"]):
            j = joints[jn]
            gain = fkp if jn in g["fingers"] else kp
            act = spec.add_actuator(name=jn, target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=gain, kv=2 * math.sqrt(gain) * 0.5)
            if j.limit is not None and j.limit.effort:
                act.forcerange = [-j.limit.effort, j.limit.effort]
                act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            if j.limit is not None and j.limit.lower is not None and j.type != "continuous":
                act.ctrlrange = [j.limit.lower, j.limit.upper]
                act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        spec.meshdir = str(tmp)  # compiled here; the file names its meshes relative to itself
        try:
            spec.compile()
        except ValueError as e:
            raise RobotImportError(f"{urdf}: the MJCF made from it does not compile: {e}") from None
        xml = spec.to_xml().replace(f' meshdir="{tmp}/"', "").replace(f' meshdir="{tmp}"', "")
        if str(tmp) in xml:
            raise RobotImportError(f"{urdf}: the written model still names the temporary folder {tmp}")
        (tmp / ROBOT_FILE).write_text(xml)
        meta = {"format": "dostwins-robot", "version": 1, "name": name, "source": str(urdf),
                "arm_joints": arm, "ee_link": g["ee_link"], "tcp": [float(x) for x in g["tcp"]],
                "fingers": list(g["fingers"]), "open": [float(x) for x in g["open"]],
                "closed": [float(x) for x in g["closed"]], "home": [float(x) for x in g["home"]],
                "base_offset": [float(x) for x in g.get("base_offset", [-0.5, 0.0, 0.0])]}
        (tmp / ROBOT_META).write_text(toml_text(meta, {}))
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return RobotImportReport(folder, len(links), len(moving), arm, list(g["fingers"]), len(written))


def resolve_mesh(filename: str, urdf: Path, levels: int = 5) -> Path:
    """A mesh path of a URDF: ``package://pkg/rest`` and ``file://`` prefixes dropped, then looked up relative to the
    URDF's folder and its parents (with and without the package name); the first candidate if none exists."""
    name = filename
    for prefix in ("package://", "file://"):
        if name.startswith(prefix):
            name = name[len(prefix):]
    p = Path(name)
    if p.is_absolute():
        return p
    tails = [p] + ([Path(*p.parts[1:])] if len(p.parts) > 1 and filename.startswith("package://") else [])
    folder = urdf.resolve().parent
    candidates = [base / t for base in [folder, *list(folder.parents)[:levels]] for t in tails]
    return next((c for c in candidates if c.is_file()), candidates[0])


def _pose(origin: Any) -> tuple[list[float], list[float]]:
    """A URDF origin (4x4, or None) as MuJoCo pos and wxyz quat."""
    if origin is None:
        return [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    import mujoco

    m = np.asarray(origin, dtype=np.float64)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, m[:3, :3].ravel())
    return m[:3, 3].tolist(), q.tolist()
