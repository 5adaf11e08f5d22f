"""Imported objects: the folder ``assets/objects/<name>/`` that ``dostwins asset import`` writes and scenes load
by name (``asset = "<name>"`` in an ``[[objects]]`` table).

Layout (every mesh in the object's frame: metres, z up, the origin at the centre of mass)::

    assets/objects/<name>/
      meta.toml        what the object is: source, scale, up, mass, density, inertia, hull count and error, ...
      visual.obj       the visual mesh (decimated to the face budget; UVs when textured, vertex colours kept)
      texture.png      its base-colour texture (textured meshes only)
      hulls/hull_NNN.obj   the convex collision pieces (CoACD)
      object.xml       the MJCF fragment: the meshes, texture and material, and one body <name> (no joint: the
                       includer adds a free joint or fixes it) with its inertial, the visual geom (group 2, no
                       contacts) and the hull geoms (group 3, contacts)
      preview.png      a rendering of the fragment
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from . import REPO_ASSETS, AssetError, read_toml

FORMAT = "dostwins-object"
VERSION = 1
META = "meta.toml"
VISUAL = "visual.obj"
TEXTURE = "texture.png"
FRAGMENT = "object.xml"
PREVIEW = "preview.png"
HULL_DIR = "hulls"
VISUAL_GROUP = 2  # drawn by policy cameras (groups 0-2), no contacts
COLLISION_GROUP = 3  # not drawn, contacts


class ObjectAssetError(AssetError, ValueError):
    """An imported object that is missing or malformed; the message names the folder or file."""


def objects_root() -> Path:
    return REPO_ASSETS / "objects"


def object_folder(name: str, root: Path | None = None) -> Path:
    """The folder of object ``name`` (``root`` default ``assets/objects``); an error naming what exists if none."""
    root = objects_root() if root is None else root
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise ObjectAssetError(f"object name {name!r}: must be a folder name under {root}")
    folder = root / name
    if not (folder / META).is_file():
        have = sorted(p.name for p in root.iterdir() if (p / META).is_file()) if root.is_dir() else []
        raise ObjectAssetError(f"{folder}: no imported object {name!r} (no {META}); imported objects: "
                               f"{', '.join(have) or 'none'} (make one: `dostwins asset import MESH --name {name}`)")
    return folder


@dataclass
class ObjectAsset:
    """An imported object as ``meta.toml`` describes it."""

    name: str
    folder: Path
    mass: float
    inertia: list[float]  # full inertia at the centre of mass: ixx, iyy, izz, ixy, ixz, iyz (kg m^2)
    hulls: list[str]
    visual: str = VISUAL
    texture: str | None = None
    rgba: list[float] = field(default_factory=lambda: [0.7, 0.7, 0.7, 1.0])
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def fragment(self) -> Path:
        return self.folder / FRAGMENT

    def hull_vertices(self) -> np.ndarray:
        return _hull_vertices(str(self.folder), tuple(self.hulls))

    def rest_height(self, rotation: np.ndarray) -> float:
        """Height of the origin above the table when the object, turned by ``rotation``, rests on it."""
        v = self.hull_vertices() @ np.asarray(rotation).T
        return float(-v[:, 2].min())


def load_object(name: str, root: Path | None = None) -> ObjectAsset:
    folder = object_folder(name, root)
    return _load(str(folder))


@lru_cache(maxsize=32)
def _load(folder_s: str) -> ObjectAsset:
    folder = Path(folder_s)
    path = folder / META
    meta = read_toml(path, ObjectAssetError, "object meta file")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ObjectAssetError(f"{path}: not a {FORMAT} version {VERSION} file (format={meta.get('format')!r}, "
                               f"version={meta.get('version')!r})")
    try:
        mass = float(meta["mass"])
        inertia = [float(x) for x in meta["inertia"]]
        hulls = [str(h) for h in meta["files"]["hulls"]]
        visual = str(meta["files"]["visual"])
        texture = meta["files"].get("texture")
        rgba = [float(x) for x in meta.get("rgba", [0.7, 0.7, 0.7, 1.0])]
    except (KeyError, TypeError, ValueError) as e:
        raise ObjectAssetError(f"{path}: missing or malformed field {e}") from None
    if not (mass > 0 and math.isfinite(mass)) or len(inertia) != 6 or not hulls:
        raise ObjectAssetError(f"{path}: mass must be > 0, inertia 6 numbers, files.hulls not empty")
    for rel in [visual, *hulls, FRAGMENT] + ([texture] if texture else []):
        if not (folder / rel).is_file():
            raise ObjectAssetError(f"{path}: names {rel}, which is missing from {folder}")
    return ObjectAsset(meta.get("name", folder.name), folder, mass, inertia, hulls, visual, texture, rgba, meta)


@lru_cache(maxsize=32)
def _hull_vertices(folder: str, hulls: tuple[str, ...]) -> np.ndarray:
    import trimesh

    return np.concatenate([np.asarray(trimesh.load(str(Path(folder) / h), force="mesh").vertices) for h in hulls])


# ------------------------------------------------------------------------------------------------ writing
def fragment_xml(name: str, mass: float, inertia: list[float], hulls: list[str], rgba: list[float],
                 texture: str | None, visual: str = VISUAL, friction: tuple[float, float, float] = (1.0, 0.005, 0.001)
                 ) -> str:
    """The MJCF fragment of an object folder (file paths relative to the fragment)."""
    q = quoteattr
    mat = f"{name}_material"
    lines = ["<mujoco model=" + q(name) + ">", '  <compiler meshdir="." texturedir="."/>', "  <asset>",
             f"    <mesh name={q(name + '_visual')} file={q(visual)}/>"]
    lines += [f"    <mesh name={q(f'{name}_hull{i}')} file={q(h)}/>" for i, h in enumerate(hulls)]
    if texture:
        lines.append(f"    <texture name={q(name + '_texture')} type=\"2d\" file={q(texture)}/>")
        lines.append(f"    <material name={q(mat)} texture={q(name + '_texture')} rgba=\"1 1 1 1\"/>")
    else:
        lines.append(f"    <material name={q(mat)} rgba=\"{_nums(rgba)}\"/>")
    lines += ["  </asset>", "  <worldbody>", f"    <body name={q(name)}>",
              f"      <inertial pos=\"0 0 0\" mass=\"{mass:.9g}\" fullinertia=\"{_nums(inertia)}\"/>",
              f"      <geom name=\"visual\" type=\"mesh\" mesh={q(name + '_visual')} material={q(mat)} "
              f"group=\"{VISUAL_GROUP}\" contype=\"0\" conaffinity=\"0\" density=\"0\"/>"]
    lines += [f"      <geom name=\"hull{i}\" type=\"mesh\" mesh={q(f'{name}_hull{i}')} group=\"{COLLISION_GROUP}\" "
              f"rgba=\"{_nums(rgba[:3] + [0.5])}\" friction=\"{_nums(list(friction))}\" density=\"0\"/>"
              for i in range(len(hulls))]
    lines += ["    </body>", "  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


def _nums(v: list[float]) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def toml_value(v: Any) -> str:
    """A value as TOML: numbers, booleans, strings, lists of them."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"cannot write {f} to TOML")
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def toml_text(top: dict[str, Any], tables: dict[str, dict[str, Any]]) -> str:
    """A TOML document from top-level keys and one level of tables (``# comment`` values are not supported)."""
    out = [f"{k} = {toml_value(v)}" for k, v in top.items()]
    for name, table in tables.items():
        out += ["", f"[{name}]"] + [f"{k} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------------ scenes
def add_to_body(mj: Any, body: Any, obj_name: str, asset: ObjectAsset, *, mass: float | None, movable: bool,
                friction: list[float], solref: list[float] | None) -> None:
    """Put the object's fragment on the scene body ``body`` (an ``MjsBody`` of ``mj``, named ``obj_name``): its
    meshes, texture and material (named ``<obj_name>/...``), its geoms (``<obj_name>/visual``,
    ``<obj_name>/hullN``) and its inertial, the mass scaled to ``mass`` when the scene gives one. Contacts
    take the scene object's ``friction`` and ``solref``."""
    import mujoco

    frag = mujoco.MjSpec.from_file(str(asset.fragment))
    meshes: dict[str, str] = {}
    for m in frag.meshes:
        new = f"{obj_name}/{m.name}"
        mj.add_mesh(name=new, file=str(asset.folder / m.file))
        meshes[m.name] = new
    textures: dict[str, str] = {}
    for t in frag.textures:
        new = f"{obj_name}/{t.name}"
        mj.add_texture(name=new, type=t.type, file=str(asset.folder / t.file))
        textures[t.name] = new
    materials: dict[str, str] = {}
    for mat in frag.materials:
        new = f"{obj_name}/{mat.name}"
        m2 = mj.add_material(name=new, rgba=mat.rgba)
        tex = mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB]
        if tex:
            m2.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = textures[tex]
        materials[mat.name] = new
    src = frag.body(asset.name)
    if src is None:
        raise ObjectAssetError(f"{asset.fragment}: no body {asset.name!r}")
    scale = 1.0 if mass is None else mass / src.mass
    body.explicitinertial = True
    body.ipos = src.ipos
    body.iquat = src.iquat
    body.mass = src.mass * scale
    full = np.asarray(src.fullinertia, dtype=np.float64)
    if np.isfinite(full).all() and np.any(full):
        body.fullinertia = full * scale
    else:
        body.inertia = np.asarray(src.inertia) * scale
    for g in src.geoms:
        collide = g.contype != 0 or g.conaffinity != 0
        kw: dict[str, Any] = {}
        if collide:
            kw.update(friction=friction, condim=6 if movable else 3)
            if solref is not None:
                kw["solref"] = solref
        if g.material:
            kw["material"] = materials[g.material]
        body.add_geom(name=f"{obj_name}/{g.name}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=meshes[g.meshname],
                      pos=g.pos, quat=g.quat, rgba=g.rgba, group=g.group, contype=g.contype,
                      conaffinity=g.conaffinity, density=0, **kw)
