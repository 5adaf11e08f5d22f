"""The triangles MuJoCo's OpenGL renderer draws for a visual geom, with the normals it lights their vertices with.

A mesh is drawn as compiled: its faces, each corner with its own normal (and texture coordinate), so a vertex here
is one (position, normal, texture coordinate) triple of the mesh. Primitives are drawn from builtin tessellations
set by the model's ``vis.quality``: a box face is ``numquads`` x ``numquads`` quads; a sphere (and an ellipsoid, a
sphere scaled per axis) has ``numslices`` slices in azimuth and ``numstacks / 2`` stacks in elevation per
hemisphere, with triangles at the poles; a capsule is an open cylinder of ``numstacks`` stacks with a hemisphere on
each end; a cylinder is that open cylinder between two disks of ``numstacks / 2`` rings. Their normals are the
smooth surface's (an ellipsoid's: the sphere's through the inverse scale). OpenGL splits each quad (v0, v1, v2, v3)
into the triangles (v0, v1, v3) and (v1, v2, v3), in the vertex order MuJoCo emits. Faces are counter-clockwise
seen from outside; everything is in the geom's frame (metres). Planes are not tessellated here (the splat renderer
leaves them to the mesh renderer). The geometry needs no MuJoCo; only reading a model does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the triangles themselves need no MuJoCo (the rasterizer's GPU tests build them without it)
    import mujoco


@dataclass
class Triangles:
    """A geom's drawn triangles in its frame: vertices, their shading normals and texture coordinates."""

    points: np.ndarray     # (V, 3) float64
    normals: np.ndarray    # (V, 3) float64, unit
    faces: np.ndarray      # (F, 3) int, counter-clockwise from outside
    uv: np.ndarray | None  # (V, 2) float64 texture coordinates (meshes that have them), else None

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit geometric normals (from the winding)."""
        p = self.points[self.faces]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _quad_triangles(quads: np.ndarray) -> np.ndarray:
    """(2Q, 3) triangles of quads (Q, 4) given in drawing order, split as OpenGL splits them."""
    q = np.asarray(quads, np.int64).reshape(-1, 4)
    return np.stack([q[:, [0, 1, 3]], q[:, [1, 2, 3]]], axis=1).reshape(-1, 3)


def box_face_grid(numquads: int) -> list[tuple[int, float, int, int, bool]]:
    """MuJoCo's six box faces: (fixed axis, its sign, axis a, axis b, whether quads run from b's far side), in the
    order it draws them (top, bottom, right, left, front, back). A face's quad (i, j) has corners (a_i, b_j) ..
    (a_i+1, b_j+1) of a grid ``2 / numquads`` wide; drawn from b's near side the corners come as (i, j), (i+1, j),
    (i+1, j+1), (i, j+1), from b's far side as (i, j+1), (i+1, j+1), (i+1, j), (i, j)."""
    del numquads  # the layout is the same at every resolution
    return [(2, 1.0, 0, 1, False), (2, -1.0, 0, 1, True), (0, 1.0, 1, 2, False), (0, -1.0, 1, 2, True),
            (1, -1.0, 0, 2, False), (1, 1.0, 0, 2, True)]


def box_triangles(half: np.ndarray, numquads: int) -> Triangles:
    """A box of half sizes ``half`` as MuJoCo draws it: per face (see :func:`box_face_grid`) a grid of
    ``(numquads + 1)^2`` vertices with the face's normal, two triangles per quad; triangle ``2 (q * numquads^2 +
    i * numquads + j) + k`` is half ``k`` of quad (i, j) of face q."""
    n = int(numquads)
    t = np.linspace(-1.0, 1.0, n + 1)
    points, normals, faces = [], [], []
    for q, (axis, sign, a, b, far) in enumerate(box_face_grid(n)):
        ga, gb = np.meshgrid(t, t, indexing="ij")  # vertex (i, j) at index i * (n + 1) + j
        p = np.zeros((ga.size, 3))
        p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), sign
        nrm = np.zeros_like(p)
        nrm[:, axis] = sign
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        i, j = i.ravel(), j.ravel()
        vid = lambda ii, jj: q * (n + 1) ** 2 + ii * (n + 1) + jj  # noqa: E731
        if far:
            quads = np.stack([vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j), vid(i, j)], axis=1)
        else:
            quads = np.stack([vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)], axis=1)
        points.append(p * half)
        normals.append(nrm)
        faces.append(_quad_triangles(quads))
    return Triangles(np.concatenate(points), np.concatenate(normals), np.concatenate(faces), None)


class _Builder:
    """Vertices and faces added piece by piece."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.count = 0

    def add(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Add vertices; returns their indices."""
        points, normals = np.asarray(points, np.float64).reshape(-1, 3), np.asarray(normals, np.float64).reshape(-1, 3)
        idx = np.arange(self.count, self.count + len(points))
        self.points.append(points)
        self.normals.append(normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300))
        self.count += len(points)
        return idx

    def triangles(self, tri: np.ndarray) -> None:
        self.faces.append(np.asarray(tri, np.int64).reshape(-1, 3))

    def quads(self, quads: np.ndarray) -> None:
        self.faces.append(_quad_triangles(quads))

    def build(self) -> Triangles:
        return Triangles(np.concatenate(self.points), np.concatenate(self.normals), np.concatenate(self.faces), None)


def _azimuths(slices: int) -> np.ndarray:
    return 2.0 * np.pi * np.arange(slices + 1) / slices


def _hemisphere(out: _Builder, sign: float, slices: int, stacks: int, radius: np.ndarray, centre_z: float) -> None:
    """A hemisphere (``sign`` +1 top, -1 bottom) of ``stacks`` rings from the equator to the pole, scaled per axis by
    ``radius`` (3,) around (0, 0, centre_z), normals through the inverse scale."""
    az = _azimuths(slices)
    el = sign * 0.5 * np.pi * np.arange(stacks) / stacks  # rings 0 .. stacks-1; the pole apart
    ring = np.stack([np.cos(az)[None] * np.cos(el)[:, None], np.sin(az)[None] * np.cos(el)[:, None],
                     np.broadcast_to(np.sin(el)[:, None], (stacks, slices + 1))], axis=-1).reshape(-1, 3)
    vid = out.add(ring * radius + [0.0, 0.0, centre_z], ring / radius).reshape(stacks, slices + 1)
    pole = out.add(np.array([[0.0, 0.0, sign * radius[2] + centre_z]]), np.array([[0.0, 0.0, sign]]))[0]
    j = np.arange(slices)
    for i in range(stacks - 1):
        v1, v2, v3, v4 = vid[i, j], vid[i, j + 1], vid[i + 1, j + 1], vid[i + 1, j]
        out.quads(np.stack([v1, v2, v3, v4] if sign > 0 else [v4, v3, v2, v1], axis=1))
    v1, v2 = vid[stacks - 1, j], vid[stacks - 1, j + 1]
    p = np.full(slices, pole)
    out.triangles(np.stack([v1, v2, p] if sign > 0 else [p, v2, v1], axis=1))


def _open_cylinder(out: _Builder, slices: int, stacks: int, radius: float, half: float) -> None:
    az = _azimuths(slices)
    h = 2.0 * np.arange(stacks + 1) / stacks - 1.0
    ring = np.stack([np.broadcast_to(np.cos(az)[None], (stacks + 1, slices + 1)),
                     np.broadcast_to(np.sin(az)[None], (stacks + 1, slices + 1)),
                     np.broadcast_to(h[:, None], (stacks + 1, slices + 1))], axis=-1).reshape(-1, 3)
    vid = out.add(ring * [radius, radius, half], ring * [1.0, 1.0, 0.0]).reshape(stacks + 1, slices + 1)
    j = np.arange(slices)
    for i in range(stacks):
        out.quads(np.stack([vid[i, j], vid[i, j + 1], vid[i + 1, j + 1], vid[i + 1, j]], axis=1))


def _disk(out: _Builder, sign: float, slices: int, rings: int, radius: float, z: float) -> None:
    az = _azimuths(slices)
    r = np.arange(1, rings + 1) / rings
    ring = np.stack([np.cos(az)[None] * r[:, None], np.sin(az)[None] * r[:, None],
                     np.zeros((rings, slices + 1))], axis=-1).reshape(-1, 3)
    normal = np.array([0.0, 0.0, sign])
    vid = out.add(ring * radius + [0.0, 0.0, z], np.tile(normal, (len(ring), 1))).reshape(rings, slices + 1)
    centre = out.add(np.array([[0.0, 0.0, z]]), normal[None])[0]
    j = np.arange(slices)
    c = np.full(slices, centre)
    out.triangles(np.stack([vid[0, j], vid[0, j + 1], c] if sign > 0 else [c, vid[0, j + 1], vid[0, j]], axis=1))
    for i in range(rings - 1):
        v1, v2, v3, v4 = vid[i + 1, j], vid[i + 1, j + 1], vid[i, j + 1], vid[i, j]
        out.quads(np.stack([v1, v2, v3, v4] if sign > 0 else [v4, v3, v2, v1], axis=1))


SMOOTH_COS = 0.8  # a mesh without texture coordinates is lit with the face normal where a vertex normal is farther


def mesh_triangles(model: mujoco.MjModel, mesh: int) -> Triangles:
    """Mesh ``mesh`` as compiled: one vertex per distinct (position, normal, texture coordinate) of its corners.
    A corner's normal is the mesh's vertex normal, except in a mesh without texture coordinates where that normal
    is more than acos(:data:`SMOOTH_COS`) from the face's: there MuJoCo lights the corner with the face normal."""
    va, fa, fn = model.mesh_vertadr[mesh], model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    pos = np.asarray(model.mesh_face[fa:fa + fn], np.int64) + va
    nrm = np.asarray(model.mesh_normal, np.float64)[
        np.asarray(model.mesh_facenormal[fa:fa + fn], np.int64) + model.mesh_normaladr[mesh]]  # (F, 3, 3)
    has_uv = model.mesh_texcoordnum[mesh] > 0
    tex = (np.asarray(model.mesh_facetexcoord[fa:fa + fn], np.int64) + model.mesh_texcoordadr[mesh]) if has_uv \
        else np.zeros_like(pos)
    if not has_uv:
        p = np.asarray(model.mesh_vert, np.float64)[pos]
        face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
        far = np.einsum("fkd,fd->fk", nrm, face) < SMOOTH_COS
        nrm = np.where(far[..., None], face[:, None], nrm)
    corners = np.concatenate([pos.reshape(-1, 1).astype(np.float64), nrm.reshape(-1, 3),
                              tex.reshape(-1, 1).astype(np.float64)], axis=1)
    unique, inverse = np.unique(corners, axis=0, return_inverse=True)
    uv = np.asarray(model.mesh_texcoord, np.float64)[unique[:, 4].astype(np.int64)] if has_uv else None
    return Triangles(np.asarray(model.mesh_vert, np.float64)[unique[:, 0].astype(np.int64)], unique[:, 1:4],
                     inverse.reshape(-1, 3), uv)


def geom_triangles(model: mujoco.MjModel, g: int) -> Triangles:
    """The triangles MuJoCo draws for geom ``g`` (mesh, box, sphere, ellipsoid, capsule, cylinder) in its frame."""
    import mujoco

    _T = mujoco.mjtGeom
    t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], np.float64)
    q = model.vis.quality
    slices, stacks = int(q.numslices), int(q.numstacks)
    if t == _T.mjGEOM_MESH:
        return mesh_triangles(model, int(model.geom_dataid[g]))
    if t == _T.mjGEOM_BOX:
        return box_triangles(size, int(q.numquads))
    out = _Builder()
    if t in (_T.mjGEOM_SPHERE, _T.mjGEOM_ELLIPSOID):
        radius = np.full(3, size[0]) if t == _T.mjGEOM_SPHERE else size
        for sign in (-1.0, 1.0):
            _hemisphere(out, sign, slices, stacks // 2, radius, 0.0)
    elif t == _T.mjGEOM_CAPSULE:
        _open_cylinder(out, slices, stacks, size[0], size[1])
        _hemisphere(out, 1.0, slices, stacks // 2, np.full(3, size[0]), size[1])
        _hemisphere(out, -1.0, slices, stacks // 2, np.full(3, size[0]), -size[1])
    elif t == _T.mjGEOM_CYLINDER:
        _disk(out, -1.0, slices, stacks // 2, size[0], -size[1])
        _open_cylinder(out, slices, stacks, size[0], size[1])
        _disk(out, 1.0, slices, stacks // 2, size[0], size[1])
    else:
        raise ValueError(f"geom {g}: type {t} has no tessellation here (planes are drawn by the mesh renderer)")
    return out.build()
