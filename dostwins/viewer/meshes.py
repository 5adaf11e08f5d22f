"""A compiled model's visible geoms as one coloured triangle mesh per body, in the body's frame, so that the
browser draws each body once and moves it by its pose (``data.xpos`` / ``data.xquat``) from then on.

Geoms are those :func:`dostwins.render.meshsplat.visual_geoms` calls visible (groups 0-2, alpha > 0),
coloured as MuJoCo draws them (:func:`~dostwins.render.meshsplat.geom_rgba`: the geom's rgba, else its
material's). A mesh geom with texture coordinates and a 2D texture (an imported textured scan) carries its texture
baked into colours: each triangle gets its own three vertices, coloured by the texture at their texture
coordinates (times the material's rgba, repeated by its ``texrepeat``, as MuJoCo draws it); a texture on a
primitive (a builtin checker on a plane) shows the material's colour. Primitives are tessellated; an infinite plane
is drawn :data:`PLANE_EXTENT` metres across."""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

from ..geometry import quat_to_mat
from ..render.meshsplat import geom_rgba, visual_geoms

PLANE_EXTENT = 4.0  # metres across an infinite plane (MuJoCo's size 0)
_T = mujoco.mjtGeom


def geom_mesh(model: mujoco.MjModel, g: int) -> trimesh.Trimesh:
    """Geom ``g`` as a triangle mesh in its own frame."""
    t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], np.float64)
    if t == _T.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
        fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
        return trimesh.Trimesh(np.asarray(model.mesh_vert[va:va + vn], np.float64),
                               np.asarray(model.mesh_face[fa:fa + fn]), process=False)
    if t == _T.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * size)
    if t == _T.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    if t == _T.mjGEOM_ELLIPSOID:
        s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        s.vertices *= size
        return s
    if t == _T.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[16, 16])
    if t == _T.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    if t == _T.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else PLANE_EXTENT / 2
        hy = size[1] if size[1] > 0 else PLANE_EXTENT / 2
        plate = trimesh.creation.box(extents=(2 * hx, 2 * hy, 1e-3))
        plate.vertices[:, 2] -= 5e-4  # its top is the plane
        return plate
    raise ValueError(f"geom {g}: type {t} has no mesh")


def geom_texture(model: mujoco.MjModel, g: int) -> np.ndarray | None:
    """The 2D RGB texture of geom ``g``'s material as uint8 [H, W, C] (row 0 = texture coordinate v = 0), or None."""
    mat = int(model.geom_matid[g])
    if mat < 0:
        return None
    t = int(model.mat_texid[mat][mujoco.mjtTextureRole.mjTEXROLE_RGB])
    if t < 0 or int(model.tex_type[t]) != mujoco.mjtTexture.mjTEXTURE_2D:
        return None
    h, w, c = int(model.tex_height[t]), int(model.tex_width[t]), int(model.tex_nchannel[t])
    return np.asarray(model.tex_data[model.tex_adr[t]: model.tex_adr[t] + h * w * c]).reshape(h, w, c)


def textured_corners(model: mujoco.MjModel, g: int, vertices: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mesh geom ``g`` with its texture baked in: (vertices [3F, 3] (one per triangle corner), faces [F, 3], uint8
    RGBA colours [3F, 4]); None when it has no texture coordinates or no 2D texture."""
    if int(model.geom_type[g]) != _T.mjGEOM_MESH:
        return None
    tex = geom_texture(model, g)
    m = int(model.geom_dataid[g])
    if tex is None or model.mesh_texcoordadr[m] < 0 or model.mesh_texcoordnum[m] == 0:
        return None
    fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
    faces = np.asarray(model.mesh_face[fa:fa + fn])
    uv = np.asarray(model.mesh_texcoord[model.mesh_texcoordadr[m] + model.mesh_facetexcoord[fa:fa + fn]], np.float64)
    mat = int(model.geom_matid[g])
    uv = np.mod(uv * np.asarray(model.mat_texrepeat[mat], np.float64), 1.0).reshape(-1, 2)
    h, w = tex.shape[:2]
    rgb = tex[np.minimum((uv[:, 1] * h).astype(int), h - 1), np.minimum((uv[:, 0] * w).astype(int), w - 1), :3]
    tint = np.clip(np.asarray(model.mat_rgba[mat], np.float64), 0, 1)
    colours = np.empty((len(rgb), 4), np.uint8)
    colours[:, :3] = np.round(rgb * tint[:3]).astype(np.uint8)
    colours[:, 3] = int(round(tint[3] * 255))
    return vertices[faces.reshape(-1)], np.arange(3 * fn).reshape(fn, 3), colours


def body_meshes(model: mujoco.MjModel) -> dict[int, trimesh.Trimesh]:
    """Body id -> its visible geoms merged into one mesh in the body's frame, with per-vertex colours."""
    parts: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for g in visual_geoms(model):
        mesh = geom_mesh(model, int(g))
        R = quat_to_mat(np.asarray(model.geom_quat[g], np.float64))
        v = mesh.vertices @ R.T + model.geom_pos[g]
        baked = textured_corners(model, int(g), v)
        if baked is None:
            rgba = np.round(np.clip(geom_rgba(model, int(g)), 0, 1) * 255).astype(np.uint8)
            baked = (v, np.asarray(mesh.faces), np.tile(rgba, (len(v), 1)))
        parts.setdefault(int(model.geom_bodyid[g]), []).append(baked)
    out = {}
    for body, items in parts.items():
        offsets = np.cumsum([0] + [len(v) for v, _f, _c in items[:-1]])
        verts = np.concatenate([v for v, _f, _c in items])
        faces = np.concatenate([f + o for (_v, f, _c), o in zip(items, offsets)])
        colours = np.concatenate([c for _v, _f, c in items])
        out[body] = trimesh.Trimesh(verts, faces, vertex_colors=colours, process=False)
    return out
