"""A mesh file made fit for simulation: loaded (OBJ, PLY, STL, GLB/GLTF), checked, repaired, scaled, turned
z-up, recentred at its centre of mass, and its visual copy decimated to a face budget with UVs and colours kept.

Two meshes come out of one file: the *solid* (geometry only, vertices merged across UV seams: what volume,
mass, inertia and the convex hulls are computed from) and the *visual* (the file's vertices with their UVs,
vertex colours and texture, decimated for rendering). Every problem is a one-line :class:`MeshError` naming
the file; what was repaired is listed in :class:`RepairReport`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from .options import MeshError

SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf")
MAX_FILE_MB = 512.0  # refused above this (a scan that size wants decimating in a mesh tool first)
MAX_FACES = 5_000_000
UP_AXES = ("x", "y", "z", "-x", "-y", "-z")


@dataclass
class RepairReport:
    """What a mesh was and what was done to it."""

    faces_in: int = 0
    vertices_in: int = 0
    merged_vertices: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    holes_filled: bool = False
    normals_fixed: bool = False
    inverted: bool = False  # the closed surface faced inwards and was turned out (the visual mesh follows)
    open_edges: int = 0  # edges with one face, after repair
    nonmanifold_edges: int = 0  # edges shared by three faces or more
    watertight: bool = False
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        fixed = [f"{n} {what}" for n, what in ((self.merged_vertices, "duplicate vertices merged"),
                                               (self.degenerate_faces, "degenerate faces dropped"),
                                               (self.duplicate_faces, "duplicate faces dropped")) if n]
        if self.holes_filled:
            fixed.append("small holes filled")
        if self.normals_fixed:
            fixed.append("face winding made consistent")
        out = [f"mesh: {self.faces_in} faces, {self.vertices_in} vertices; "
               f"fixed: {', '.join(fixed) if fixed else 'nothing'}",
               "watertight: yes" if self.watertight else
               f"watertight: no ({self.open_edges} open edges, {self.nonmanifold_edges} non-manifold edges)"]
        return out + [f"warning: {w}" for w in self.warnings]


def load_mesh(path: str | Path) -> tuple[trimesh.Trimesh, list[str]]:
    """One triangle mesh from a mesh file (a GLB/GLTF scene's meshes concatenated, in their scene poses) and
    warnings (textures the file names but that are missing)."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such mesh file")
    if path.suffix.lower() not in SUFFIXES:
        raise MeshError(f"{path}: unsupported mesh format {path.suffix!r} (formats: {', '.join(SUFFIXES)})")
    mb = path.stat().st_size / 2 ** 20
    if mb > MAX_FILE_MB:
        raise MeshError(f"{path}: {mb:.0f} MB is too large to import (limit {MAX_FILE_MB:.0f} MB): decimate it in "
                        f"a mesh tool first")
    warnings = missing_textures(path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # noqa: BLE001 - trimesh and its loaders raise anything on a broken file
        raise MeshError(f"{path}: cannot read the mesh: {type(e).__name__}: {e}") from None
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not parts:
            raise MeshError(f"{path}: the file holds no triangles")
        mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise MeshError(f"{path}: holds a {type(loaded).__name__}, not a triangle mesh (a point cloud? use --points)")
    if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise MeshError(f"{path}: the mesh is empty (no faces)")
    if len(mesh.faces) > MAX_FACES:
        raise MeshError(f"{path}: {len(mesh.faces)} faces is too many to import (limit {MAX_FACES}): decimate it "
                        f"in a mesh tool first")
    if not np.isfinite(mesh.vertices).all():
        raise MeshError(f"{path}: vertices with NaN or infinite coordinates")
    return mesh, warnings


def missing_textures(path: Path) -> list[str]:
    """Image files an OBJ's materials or a GLTF's images name that do not exist (the mesh is then imported
    without them, which the caller is told)."""
    out: list[str] = []
    suffix = path.suffix.lower()
    if suffix == ".obj":
        text = path.read_text(errors="replace")
        for lib in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
            mtl = path.parent / lib
            if not mtl.is_file():
                out.append(f"{path}: material library {lib} is missing: imported without its materials")
                continue
            for img in re.findall(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl.read_text(errors="replace"),
                                  flags=re.M):
                if not (mtl.parent / img).is_file():
                    out.append(f"{mtl}: texture {img} is missing: imported without it")
    elif suffix == ".gltf":
        try:
            doc = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise MeshError(f"{path}: not valid glTF JSON: {e}") from None
        for img in doc.get("images", []):
            uri = img.get("uri")
            if uri and not uri.startswith("data:") and not (path.parent / uri).is_file():
                out.append(f"{path}: texture {uri} is missing: imported without it")
    return out


def up_rotation(up: str) -> np.ndarray:
    """The rotation (3x3) taking the mesh's ``up`` axis to +z (a right-handed turn, no mirroring)."""
    if up not in UP_AXES:
        raise MeshError(f"--up: {up!r} is not one of {', '.join(UP_AXES)}")
    axis = np.zeros(3)
    axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
    z = np.array([0.0, 0.0, 1.0])
    if np.allclose(axis, z):
        return np.eye(3)
    if np.allclose(axis, -z):
        return np.diag([1.0, -1.0, -1.0])  # half a turn about x
    return trimesh.geometry.align_vectors(axis, z)[:3, :3]


def repair(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, RepairReport]:
    """The solid: ``mesh``'s geometry with vertices merged, degenerate and duplicate faces dropped, small holes
    filled and the winding made consistent (outward when closed); and the report of what was done."""
    rep = RepairReport(faces_in=len(mesh.faces), vertices_in=len(mesh.vertices))
    solid = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)
    n = len(solid.vertices)
    solid.merge_vertices(merge_tex=True, merge_norm=True)
    rep.merged_vertices = n - len(solid.vertices)
    keep = solid.nondegenerate_faces()
    rep.degenerate_faces = int((~keep).sum())
    solid.update_faces(keep)
    unique = solid.unique_faces()
    rep.duplicate_faces = int(len(solid.faces) - unique.sum())
    solid.update_faces(unique)
    solid.remove_unreferenced_vertices()
    if len(solid.faces) == 0:
        raise MeshError("every face is degenerate (zero area): nothing left to import")
    if not solid.is_watertight:
        rep.holes_filled = bool(trimesh.repair.fill_holes(solid))
    if not solid.is_winding_consistent:
        trimesh.repair.fix_winding(solid)
        rep.normals_fixed = True
    if solid.is_watertight:
        if solid.volume < 0:
            solid.invert()
            rep.normals_fixed = rep.inverted = True
    _, counts = np.unique(solid.edges_sorted, axis=0, return_counts=True)
    rep.open_edges = int((counts == 1).sum())
    rep.nonmanifold_edges = int((counts > 2).sum())
    rep.watertight = bool(solid.is_watertight and solid.volume > 0)
    return solid, rep


def transform(mesh: trimesh.Trimesh, matrix: np.ndarray) -> None:
    """Apply a 4x4 similarity (rotation, uniform scale, translation) in place, UVs and colours untouched."""
    mesh.apply_transform(matrix)


def placement(solid: trimesh.Trimesh, scale: float, up: str, centre: np.ndarray | None = None) -> np.ndarray:
    """The 4x4 transform from file coordinates to the object's frame: scaled, ``up`` turned to +z, and the
    origin at ``centre`` (file coordinates; default the solid's centre of mass, or its bounding-box centre when
    the solid is open)."""
    if not (np.isfinite(scale) and scale > 0):
        raise MeshError(f"--scale: must be > 0, got {scale}")
    if centre is None:
        centre = solid.center_mass if solid.is_watertight and solid.volume > 0 else solid.bounds.mean(axis=0)
    m = np.eye(4)
    m[:3, :3] = up_rotation(up) * scale
    m[:3, 3] = -m[:3, :3] @ np.asarray(centre, dtype=np.float64)
    return m


def decimate_visual(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """``mesh`` with at most ``faces`` faces (quadric decimation); its UVs and vertex colours carried over to
    the new vertices from the nearest point of the original surface (barycentric), its texture kept. A mesh
    within the budget is returned as it is."""
    if faces < 4:
        raise MeshError(f"--faces: at least 4, got {faces}")
    if len(mesh.faces) <= faces:
        return mesh
    geometry = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    geometry.merge_vertices(merge_tex=True, merge_norm=True)
    small = geometry.simplify_quadric_decimation(face_count=faces)
    small = trimesh.Trimesh(small.vertices, small.faces, process=False)
    visual = mesh.visual
    uv = getattr(visual, "uv", None) if visual.kind == "texture" else None
    colours = visual.vertex_colors if visual.kind == "vertex" else None
    if uv is None and colours is None:
        if visual.kind == "face":  # one colour per face: each new face takes its nearest old face's
            _, _, tri = trimesh.proximity.closest_point(mesh, small.triangles_center)
            small.visual = trimesh.visual.ColorVisuals(small, face_colors=visual.face_colors[tri])
        return small
    closest, _, tri = trimesh.proximity.closest_point(mesh, small.vertices)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
    corners = mesh.faces[tri]  # (n, 3) old vertex ids
    if uv is not None:
        new_uv = np.einsum("nk,nkj->nj", bary, np.asarray(uv)[corners])
        small.visual = trimesh.visual.TextureVisuals(uv=new_uv, material=visual.material)
    else:
        c = np.einsum("nk,nkj->nj", bary, np.asarray(colours, dtype=np.float64)[corners])
        small.visual = trimesh.visual.ColorVisuals(small, vertex_colors=np.clip(np.round(c), 0, 255).astype(np.uint8))
    return small


def texture_image(mesh: trimesh.Trimesh) -> object | None:
    """The mesh's base-colour texture (a PIL image) if it has UVs and one."""
    if mesh.visual.kind != "texture" or getattr(mesh.visual, "uv", None) is None:
        return None
    mat = mesh.visual.material
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    if img is None or min(img.size) < 2:  # trimesh's stand-in for a material it could not read
        return None
    return img


def mean_colour(mesh: trimesh.Trimesh) -> list[float]:
    """An RGBA in [0, 1] standing for the mesh's look where no texture is drawn (vertex/face colours, the
    material's base colour, else a neutral grey)."""
    v = mesh.visual
    if v.kind in ("vertex", "face"):
        c = (v.vertex_colors if v.kind == "vertex" else v.face_colors).astype(np.float64).mean(axis=0) / 255
        return [round(float(x), 4) for x in c]
    mat = getattr(v, "material", None)
    for attr in ("baseColorFactor", "diffuse"):
        c = getattr(mat, attr, None)
        if c is not None:
            c = np.asarray(c, dtype=np.float64).ravel()
            c = c / 255 if c.max() > 1 else c
            return [round(float(x), 4) for x in (list(c[:3]) + [1.0])]
    return [0.7, 0.7, 0.7, 1.0]


def stable_tilt(solid: trimesh.Trimesh, com: np.ndarray) -> tuple[np.ndarray, float]:
    """The smallest rotation (3x3, about the origin) that sets ``solid`` (centre of mass ``com``) on the stable
    resting face of its convex hull nearest to its current bottom, and its angle in degrees: an object placed
    on a table in that orientation stays put instead of tipping over in the first steps."""
    hull = solid.convex_hull
    transforms, _ = hull.compute_stable_poses(center_mass=np.asarray(com, dtype=np.float64), sigma=0.0, n_samples=1)
    best, best_cos = np.eye(3), -2.0
    for t in transforms:
        down = t[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # the face normal, in the object's frame, that rests
        cos = -down[2]  # 1: already the bottom
        if cos > best_cos:
            best_cos, best = cos, trimesh.geometry.align_vectors(down, [0.0, 0.0, -1.0])[:3, :3]
    return best, float(np.degrees(np.arccos(np.clip(best_cos, -1.0, 1.0))))
