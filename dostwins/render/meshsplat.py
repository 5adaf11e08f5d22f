"""Mesh -> splat: Gaussian splats for assets that have no scan, sampled from a compiled MuJoCo model.

Every visible geom (mesh, box, sphere, capsule, cylinder, ellipsoid, plane clipped to a finite size) is
sampled area-uniformly at about one sample per ``spacing**2`` of surface. Each sample becomes a flat
gaussian lying in the surface: standard deviation ~``spacing`` along the two tangent axes (neighbours
overlap, so the surface renders closed) and ~``spacing / 10`` along the normal, which is the gaussian's
local z axis. Colours are the geom's effective rgba (MuJoCo's rule: the geom rgba, unless it is the
default grey and the geom has a material, then the material's rgba), modulated by the material's 2D RGB
texture where the mesh has texture coordinates. SH degree 0.

Frames and units: samples are returned in the local frame of the body that owns the geom (for body 0,
the world), in metres; ``SurfaceSamples.in_world`` moves them to the body poses of an ``MjData``.
Everything is deterministic given ``seed``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from .splats import Splats, quat_matrices

_T = mujoco.mjtGeom
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_SUPPORTED = {int(_T.mjGEOM_PLANE), int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE), int(_T.mjGEOM_ELLIPSOID),
              int(_T.mjGEOM_CYLINDER), int(_T.mjGEOM_BOX), int(_T.mjGEOM_MESH)}


@dataclass
class SurfaceSamples:
    """Area-uniform surface samples of visual geoms, each in its body's local frame (metres)."""

    body: np.ndarray     # (N,) int body id of the geom's body
    geom: np.ndarray     # (N,) int geom id
    points: np.ndarray   # (N, 3) float64, body frame
    normals: np.ndarray  # (N, 3) float64 unit outward normals, body frame
    rgba: np.ndarray     # (N, 4) float32 colour in [0, 1] (texture x effective rgba)
    spacing: float       # the spacing used (metres), larger than asked when a count cap applied

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, index: np.ndarray) -> "SurfaceSamples":
        return SurfaceSamples(self.body[index], self.geom[index], self.points[index], self.normals[index],
                              self.rgba[index], self.spacing)

    def in_world(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(points, normals) in the world frame at the body poses of ``data`` (``xpos``/``xmat``, so run
        ``mj_kinematics`` or ``mj_forward`` first)."""
        R = np.asarray(data.xmat, dtype=np.float64).reshape(-1, 3, 3)[self.body]
        pos = np.asarray(data.xpos, dtype=np.float64)[self.body]
        return (pos + np.einsum("nij,nj->ni", R, self.points), np.einsum("nij,nj->ni", R, self.normals))


# ---------------------------------------------------------------------------------------------- geoms
def visual_geoms(model: mujoco.MjModel, geom_groups: Sequence[int] = (0, 1, 2),
                 bodies: Sequence[int] | None = None) -> np.ndarray:
    """Ids of the geoms that are drawn: group in ``geom_groups``, effective alpha > 0, a supported type,
    and (when given) owned by one of ``bodies``."""
    g = np.arange(model.ngeom)
    keep = np.isin(model.geom_group, list(geom_groups)) & np.isin(model.geom_type, list(_SUPPORTED))
    keep &= np.array([geom_rgba(model, i)[3] > 0 for i in g], dtype=bool).reshape(-1)
    if bodies is not None:
        keep &= np.isin(model.geom_bodyid, list(bodies))
    return g[keep]


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """The rgba MuJoCo draws geom ``g`` with: its own rgba unless that is the default grey and it has a
    material, in which case the material's."""
    rgba = np.asarray(model.geom_rgba[g], np.float32)
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.array_equal(rgba, _DEFAULT_RGBA):
        return np.asarray(model.mat_rgba[mat], np.float32)
    return rgba


def _mesh_arrays(model: mujoco.MjModel, mesh: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) in the geom frame, faces (F, 3) indices into them) of mesh ``mesh``."""
    va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    fa, fn = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    return np.asarray(model.mesh_vert[va:va + vn], np.float64), np.asarray(model.mesh_face[fa:fa + fn])


def _triangle_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def _ellipsoid_area(a: float, b: float, c: float) -> float:
    """Knud Thomsen's approximation (relative error < 1.1%); used only to choose a sample count."""
    p = 1.6075
    return float(4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p))


def geom_area(model: mujoco.MjModel, g: int, plane_extent: float = 1.0) -> float:
    """Surface area (m^2) of geom ``g``; planes count their top side, clipped to ``plane_extent`` half size."""
    t, s = int(model.geom_type[g]), np.asarray(model.geom_size[g], np.float64)
    if t == _T.mjGEOM_PLANE:
        hx, hy = _plane_half(s, plane_extent)
        return 4 * hx * hy
    if t == _T.mjGEOM_SPHERE:
        return 4 * np.pi * s[0] ** 2
    if t == _T.mjGEOM_CAPSULE:
        return 4 * np.pi * s[0] ** 2 + 4 * np.pi * s[0] * s[1]
    if t == _T.mjGEOM_CYLINDER:
        return 2 * np.pi * s[0] ** 2 + 4 * np.pi * s[0] * s[1]
    if t == _T.mjGEOM_ELLIPSOID:
        return _ellipsoid_area(*s)
    if t == _T.mjGEOM_BOX:
        return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
    if t == _T.mjGEOM_MESH:
        v, f = _mesh_arrays(model, int(model.geom_dataid[g]))
        return float(_triangle_areas(v, f).sum())
    raise ValueError(f"geom {g}: type {t} is not sampled")


def _plane_half(size: np.ndarray, extent: float) -> tuple[float, float]:
    """Half sizes of a plane's finite patch: its own size where set (> 0), clipped to ``extent``."""
    return tuple(float(min(h, extent)) if h > 0 else float(extent) for h in size[:2])


# ---------------------------------------------------------------------------------------------- sampling
def _unit_vectors(n: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _sample_box(half: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    face_area = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = rng.choice(6, size=n, p=face_area / face_area.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p = rng.uniform(-1, 1, (n, 3)) * half
    rows = np.arange(n)
    p[rows, axis] = sign * half[axis]
    normal = np.zeros((n, 3))
    normal[rows, axis] = sign
    return p, normal


def _sample_sphere(r: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d = _unit_vectors(n, rng)
    return r * d, d


def _sample_capsule(r: float, h: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Axis z; the two hemispherical caps together are one sphere split at its equator."""
    side = rng.uniform(size=n) < (4 * np.pi * r * h) / (4 * np.pi * r * r + 4 * np.pi * r * h)
    p, normal = np.empty((n, 3)), np.empty((n, 3))
    p[side], normal[side] = _cylinder_side(r, h, int(side.sum()), rng)
    d = _unit_vectors(int((~side).sum()), rng)
    p[~side] = r * d + np.c_[np.zeros((len(d), 2)), np.where(d[:, 2] >= 0, h, -h)]
    normal[~side] = d
    return p, normal


def _cylinder_side(r: float, h: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    phi = rng.uniform(0, 2 * np.pi, n)
    normal = np.c_[np.cos(phi), np.sin(phi), np.zeros(n)]
    return np.c_[r * normal[:, :2], rng.uniform(-h, h, n)], normal


def _sample_cylinder(r: float, h: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    side = rng.uniform(size=n) < (4 * np.pi * r * h) / (2 * np.pi * r * r + 4 * np.pi * r * h)
    p, normal = np.empty((n, 3)), np.empty((n, 3))
    p[side], normal[side] = _cylinder_side(r, h, int(side.sum()), rng)
    m = int((~side).sum())
    rho, phi = r * np.sqrt(rng.uniform(size=m)), rng.uniform(0, 2 * np.pi, m)
    z = np.where(rng.uniform(size=m) < 0.5, h, -h)
    p[~side] = np.c_[rho * np.cos(phi), rho * np.sin(phi), z]
    normal[~side] = np.c_[np.zeros((m, 2)), np.sign(z)]
    return p, normal


def _sample_ellipsoid(radii: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sphere directions u mapped by diag(radii), kept with probability proportional to the area element
    |u / radii| (the image of the unit sphere's area under the linear map), so the result is area-uniform."""
    out: list[np.ndarray] = []
    have = 0
    wmax = 1.0 / radii.min()
    while have < n:
        u = _unit_vectors(max(2 * (n - have), 16), rng)
        w = np.linalg.norm(u / radii, axis=1)
        u = u[rng.uniform(size=len(u)) * wmax < w]
        out.append(u)
        have += len(u)
    u = np.concatenate(out)[:n]
    normal = u / radii
    return u * radii, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _sample_plane(half: tuple[float, float], n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = np.c_[rng.uniform(-half[0], half[0], n), rng.uniform(-half[1], half[1], n), np.zeros(n)]
    return p, np.tile([0.0, 0.0, 1.0], (n, 1))


def _mesh_draws(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(faces, barycentric a, b) of ``n`` area-uniform points on the triangles ``f`` of vertices ``v``."""
    areas = _triangle_areas(v, f)
    face = rng.choice(len(f), size=n, p=areas / areas.sum())
    a, b = rng.uniform(size=n), rng.uniform(size=n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    return face, a, b


def _sample_mesh(model: mujoco.MjModel, mesh: int, n: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(points, face normals, texture uv or None) of ``n`` area-uniform samples of mesh ``mesh``."""
    v, f = _mesh_arrays(model, mesh)
    face, a, b = _mesh_draws(v, f, n, rng)
    tri = f[face]
    e1, e2 = v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]
    p = v[tri[:, 0]] + a[:, None] * e1 + b[:, None] * e2
    normal = np.cross(e1, e2)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    uv = None
    if model.mesh_texcoordnum[mesh] > 0:
        ta = model.mesh_texcoordadr[mesh]
        tc = np.asarray(model.mesh_texcoord[ta:ta + model.mesh_texcoordnum[mesh]], np.float64)
        ti = np.asarray(model.mesh_facetexcoord[model.mesh_faceadr[mesh] + face])
        uv = tc[ti[:, 0]] + a[:, None] * (tc[ti[:, 1]] - tc[ti[:, 0]]) + b[:, None] * (tc[ti[:, 2]] - tc[ti[:, 0]])
    return p, normal, uv


def _texture_rgb(model: mujoco.MjModel, g: int, uv: np.ndarray) -> np.ndarray | None:
    """(N, 3) colours of the geom's material 2D RGB texture at ``uv`` (nearest texel, repeated), or None."""
    mat = int(model.geom_matid[g])
    if mat < 0:
        return None
    texids = np.atleast_1d(model.mat_texid[mat])
    roles = [int(mujoco.mjtTextureRole.mjTEXROLE_RGB), int(mujoco.mjtTextureRole.mjTEXROLE_RGBA)]
    tex = next((int(texids[r]) for r in roles if r < len(texids) and texids[r] >= 0), -1)
    if tex < 0 or model.tex_type[tex] != mujoco.mjtTexture.mjTEXTURE_2D:
        return None
    w, h, c = int(model.tex_width[tex]), int(model.tex_height[tex]), int(model.tex_nchannel[tex])
    img = np.asarray(model.tex_data[model.tex_adr[tex]: model.tex_adr[tex] + w * h * c]).reshape(h, w, c)
    uv = uv * np.asarray(model.mat_texrepeat[mat], np.float64)
    col = np.floor(uv[:, 0] * w).astype(np.int64) % w
    row = np.floor(uv[:, 1] * h).astype(np.int64) % h
    rgb = img[row, col, :3].astype(np.float32) / 255.0
    return rgb if c >= 3 else np.repeat(rgb[:, :1], 3, axis=1)


def sample_geom(model: mujoco.MjModel, g: int, n: int, rng: np.random.Generator, plane_extent: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` area-uniform samples of geom ``g`` in its body's frame: (points (n, 3) m, unit outward
    normals (n, 3), rgba (n, 4))."""
    t, s = int(model.geom_type[g]), np.asarray(model.geom_size[g], np.float64)
    uv = None
    if t == _T.mjGEOM_PLANE:
        p, normal = _sample_plane(_plane_half(s, plane_extent), n, rng)
    elif t == _T.mjGEOM_SPHERE:
        p, normal = _sample_sphere(s[0], n, rng)
    elif t == _T.mjGEOM_CAPSULE:
        p, normal = _sample_capsule(s[0], s[1], n, rng)
    elif t == _T.mjGEOM_CYLINDER:
        p, normal = _sample_cylinder(s[0], s[1], n, rng)
    elif t == _T.mjGEOM_ELLIPSOID:
        p, normal = _sample_ellipsoid(s, n, rng)
    elif t == _T.mjGEOM_BOX:
        p, normal = _sample_box(s, n, rng)
    elif t == _T.mjGEOM_MESH:
        p, normal, uv = _sample_mesh(model, int(model.geom_dataid[g]), n, rng)
    else:
        raise ValueError(f"geom {g}: type {t} is not sampled")
    rgba = np.tile(geom_rgba(model, g), (n, 1))
    tex = _texture_rgb(model, g, uv) if uv is not None else None
    if tex is not None:
        rgba[:, :3] *= tex
    R = quat_matrices(np.asarray(model.geom_quat[g]))
    return np.asarray(model.geom_pos[g], np.float64) + p @ R.T, normal @ R.T, rgba


def sample_surfaces(model: mujoco.MjModel, spacing: float = 0.005, geom_groups: Sequence[int] = (0, 1, 2), *,
                    bodies: Sequence[int] | None = None, max_samples: int | None = None, seed: int = 0,
                    plane_extent: float = 1.0) -> SurfaceSamples:
    """Area-uniform samples of every visual geom (see ``visual_geoms``), about one per ``spacing**2`` m^2,
    in body-local frames. With ``max_samples``, the spacing grows so that the expected count stays under it.
    Each geom gets ``floor(area / spacing**2 + u)`` samples (u uniform), at least one; the total never
    exceeds ``max_samples``."""
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    geoms = visual_geoms(model, geom_groups, bodies)
    areas = np.array([geom_area(model, int(g), plane_extent) for g in geoms])
    if max_samples is not None and areas.sum() / spacing ** 2 > max_samples:
        spacing = float(np.sqrt(areas.sum() / max_samples))
    rng = np.random.default_rng(seed)
    counts = np.maximum(1, np.floor(areas / spacing ** 2 + rng.uniform(size=len(areas)))).astype(int)
    parts = [sample_geom(model, int(g), int(k), rng, plane_extent) for g, k in zip(geoms, counts, strict=True)]
    if not parts:
        e3 = np.zeros((0, 3))
        return SurfaceSamples(np.zeros(0, int), np.zeros(0, int), e3, e3, np.zeros((0, 4), np.float32), spacing)
    geom = np.repeat(geoms, counts)
    out = SurfaceSamples(np.asarray(model.geom_bodyid[geom], int), geom,
                         np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                         np.concatenate([p[2] for p in parts]).astype(np.float32), spacing)
    if max_samples is not None and len(out) > max_samples:  # rounding and one-per-geom can overshoot a little
        out = out.subset(np.sort(rng.choice(len(out), max_samples, replace=False)))
    return out


# ---------------------------------------------------------------------------------------------- splats
def normal_quats(normals: np.ndarray) -> np.ndarray:
    """(N, 4) unit wxyz quaternions of the shortest rotations taking +z to the unit ``normals`` (N, 3)."""
    n = np.asarray(normals, np.float64)
    q = np.c_[1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))]
    down = q[:, 0] < 1e-9  # normal = -z: half a turn about x
    q[down] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def splats_from_samples(samples: SurfaceSamples, opacity: float = 0.95, tangent_std: float | None = None,
                        normal_std: float | None = None) -> list[tuple[int, Splats]]:
    """One flat-gaussian Splats per body, in that body's frame: tangent std ``tangent_std`` (default the
    samples' spacing), normal std ``normal_std`` (default spacing / 10), opacity ``opacity`` x geom alpha."""
    ts = samples.spacing if tangent_std is None else tangent_std
    ns = samples.spacing / 10 if normal_std is None else normal_std
    out = []
    for b in np.unique(samples.body):
        s = samples.subset(samples.body == b)
        scales = np.tile(np.array([ts, ts, ns], np.float32), (len(s), 1))
        out.append((int(b), Splats.from_rgb(s.points, normal_quats(s.normals), scales,
                                            opacity * s.rgba[:, 3], s.rgba[:, :3])))
    return out


def splats_from_model(model: mujoco.MjModel, spacing: float = 0.005, geom_groups: Sequence[int] = (0, 1, 2), *,
                      max_splats: int = 500_000, seed: int = 0, opacity: float = 0.95,
                      bodies: Sequence[int] | None = None, plane_extent: float = 1.0) -> list[tuple[int, Splats]]:
    """Splats for every body with visual geoms, as ``[(body id, Splats in that body's local frame)]`` sorted
    by body id (body 0 = world: floor, table, fixtures). About one gaussian per ``spacing**2`` m^2 of surface;
    when that exceeds ``max_splats`` the spacing grows to fit. Planes are clipped to ``plane_extent`` (m)
    half size. Collision-only geoms (group not in ``geom_groups``, or alpha 0) are skipped."""
    samples = sample_surfaces(model, spacing, geom_groups, bodies=bodies, max_samples=max_splats, seed=seed,
                              plane_extent=plane_extent)
    return splats_from_samples(samples, opacity)


# ---------------------------------------------------------------------------------------------- faithful splats
PIXELS_PER_SPLAT = 1.0  # splat spacing: this many pixels of the finest camera at the geom's nearest distance
MIN_SPACING = 0.0005  # metres: no splats finer than this (a wrist camera a few centimetres from the fingers)
BOX_INTERIOR = 0.012  # metres: the largest splats inside a box face (they carry only the smooth lighting)
TANGENT_SIGMA = 0.8  # splat std along the surface, in cell widths (a box face's grid cells)
RANDOM_SIGMA = 0.75  # splat std along the surface, in spacings (randomly placed samples of curved geoms)
NORMAL_SIGMA = 0.05  # splat std along the normal, in cell widths / spacings
GRADING = 1.5  # growth of a box face's cells from its edges inwards
EDGE_SIGMA = 0.5  # at most this x the distance to the face's nearest edge: splats do not bleed over edges


@dataclass
class FaithfulSplats:
    """Splats laid on the visual geoms, in body frames: rotation (wxyz) and per-axis std of each flat gaussian
    (thin along its local z, the surface normal), the normal it is shaded with (a mesh's interpolated vertex
    normal, as MuJoCo shades meshes), its colour and geom."""

    body: np.ndarray     # (N,) int
    geom: np.ndarray     # (N,) int
    means: np.ndarray    # (N, 3) float64, body frame
    quats: np.ndarray    # (N, 4) float64 wxyz, body frame
    scales: np.ndarray   # (N, 3) float64 metres
    normals: np.ndarray  # (N, 3) float64 unit shading normals, body frame
    rgba: np.ndarray     # (N, 4) float32

    def __len__(self) -> int:
        return len(self.means)


def geom_spacings(model: mujoco.MjModel, geoms: np.ndarray, seen: Sequence[tuple[np.ndarray, np.ndarray, float]],
                  spacing: float = 0.005, pixels: float = PIXELS_PER_SPLAT) -> np.ndarray:
    """Per geom, the splat spacing (metres) that puts ``pixels`` pixels between neighbouring splats where a camera
    sees it nearest. ``seen`` holds, per camera, what it sees at a reference pose: (geom id per pixel, -1 for
    none; z depth per pixel in metres; the camera's radians per pixel). A geom no camera sees keeps ``spacing``;
    none is finer than :data:`MIN_SPACING` or coarser than ``spacing``."""
    out = np.full(len(geoms), float(spacing))
    where = {int(g): i for i, g in enumerate(geoms)}
    for seg, depth, pixel in seen:
        ids = seg.reshape(-1)
        z = depth.reshape(-1)
        ok = (ids >= 0) & np.isfinite(z) & (z > 0)
        for g in np.unique(ids[ok]):
            i = where.get(int(g))
            if i is not None:
                out[i] = min(out[i], pixels * pixel * float(np.percentile(z[ok & (ids == g)], 2)))
    return np.maximum(out, MIN_SPACING)


def _graded_cells(half: float, interior: float, edge: float, ratio: float = GRADING
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(centres, widths) of 1-D cells covering [-half, half]: ``edge`` wide at both ends, growing by ``ratio``
    towards the middle up to ``interior``, equal cells in between."""
    ends: list[float] = []
    w, used = edge, 0.0
    while w < interior and used + w <= 0.5 * half:
        ends.append(w)
        used += w
        w *= ratio
    inner = 2.0 * half - 2.0 * used
    n = max(1, int(np.ceil(inner / interior - 1e-9)))
    widths = np.array(ends + [inner / n] * n + ends[::-1])
    right = -half + np.cumsum(widths)
    return right - widths / 2.0, widths


def _mat_quats(R: np.ndarray) -> np.ndarray:
    """(N, 4) wxyz unit quaternions of rotation matrices (N, 3, 3)."""
    out = np.empty((len(R), 4))
    for i, m in enumerate(R):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(m, np.float64).reshape(9))
    return out


def _box_face_splats(half: np.ndarray, interior: float, edge: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Graded grids on the 6 faces of a box in its geom frame: (centres, rotation matrices (N, 3, 3) whose z is
    the outward normal, scales, normals)."""
    P, Rs, S, N = [], [], [], []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3  # (u, v, axis) is right-handed
        cu, wu = _graded_cells(half[u], interior, edge)
        cv, wv = _graded_cells(half[v], interior, edge)
        gu, gv = np.meshgrid(cu, cv, indexing="ij")
        # std per axis: TANGENT_SIGMA cell widths, but at most EDGE_SIGMA x the distance to the face's edge
        su = np.minimum(TANGENT_SIGMA * wu, EDGE_SIGMA * (half[u] - np.abs(cu)))
        sv = np.minimum(TANGENT_SIGMA * wv, EDGE_SIGMA * (half[v] - np.abs(cv)))
        su, sv = np.meshgrid(su, sv, indexing="ij")
        n = gu.size
        for sign in (1.0, -1.0):
            p = np.zeros((n, 3))
            p[:, u], p[:, v], p[:, axis] = gu.ravel(), gv.ravel(), sign * half[axis]
            R = np.zeros((3, 3))
            R[u, 0], R[v, 1], R[axis, 2] = 1.0, sign, sign  # x along u, z outward, y = z x x
            s = np.c_[su.ravel(), sv.ravel(), NORMAL_SIGMA * np.minimum(su, sv).ravel()]
            normal = np.zeros((n, 3))
            normal[:, axis] = sign
            P.append(p)
            Rs.append(np.repeat(R[None], n, axis=0))
            S.append(s)
            N.append(normal)
    return np.concatenate(P), np.concatenate(Rs), np.concatenate(S), np.concatenate(N)


def _mesh_vertex_normals(model: mujoco.MjModel, mesh: int, face: np.ndarray, a: np.ndarray, b: np.ndarray
                         ) -> np.ndarray:
    """Interpolated vertex normals (the ones MuJoCo shades with) at barycentric (a, b) of faces ``face``."""
    na = model.mesh_normaladr[mesh]
    fn = np.asarray(model.mesh_facenormal[model.mesh_faceadr[mesh] + face])
    nrm = np.asarray(model.mesh_normal, np.float64)[na + fn]  # (n, 3 corners, 3)
    out = (1 - a - b)[:, None] * nrm[:, 0] + a[:, None] * nrm[:, 1] + b[:, None] * nrm[:, 2]
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _random_geom_splats(model: mujoco.MjModel, g: int, spacing: float, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples of a curved geom or mesh in its body frame: (points, orientation normals, shading
    normals, scales, rgba)."""
    n = max(1, int(np.floor(geom_area(model, g) / spacing ** 2 + rng.uniform())))
    if int(model.geom_type[g]) == _T.mjGEOM_MESH:
        mesh = int(model.geom_dataid[g])
        state = rng.bit_generator.state
        p, normal, rgba = sample_geom(model, g, n, rng)
        rng.bit_generator.state = state  # the same draws again: the faces and barycentrics of those points
        face, a, b = _mesh_draws(*_mesh_arrays(model, mesh), n, rng)
        R = quat_matrices(np.asarray(model.geom_quat[g]))
        shading = _mesh_vertex_normals(model, mesh, face, a, b) @ R.T
        shading = np.where(np.sum(shading * normal, axis=1, keepdims=True) > 0, shading, normal)
    else:
        p, normal, rgba = sample_geom(model, g, n, rng)
        shading = normal
    s = np.tile([RANDOM_SIGMA * spacing, RANDOM_SIGMA * spacing, NORMAL_SIGMA * spacing], (len(p), 1))
    return p, normal, shading, s, rgba


def faithful_splats(model: mujoco.MjModel, spacings: np.ndarray, geoms: np.ndarray, seed: int = 0
                    ) -> FaithfulSplats:
    """Splats of ``geoms`` (each with its spacing from :func:`geom_spacings`) in body frames. A box gets a grid
    per face, graded from cells of its spacing at the edges and corners (so they stay sharp) to
    :data:`BOX_INTERIOR` inside, each gaussian as wide as its cell (x :data:`TANGENT_SIGMA`) along the face's
    axes; other geoms get area-uniform samples at their spacing; a mesh's splats are shaded with its
    interpolated vertex normals. Planes are not splatted (:func:`splat_geoms`)."""
    rng = np.random.default_rng(seed)
    parts = []
    for g, spacing in zip(np.asarray(geoms, int), spacings, strict=True):
        R = quat_matrices(np.asarray(model.geom_quat[g]))
        pos = np.asarray(model.geom_pos[g], np.float64)
        if int(model.geom_type[g]) == _T.mjGEOM_BOX:
            p, rot, s, normal = _box_face_splats(np.asarray(model.geom_size[g], np.float64),
                                                 max(float(spacing), BOX_INTERIOR), float(spacing))
            quat = _mat_quats(R[None] @ rot)
            p, normal = pos + p @ R.T, normal @ R.T
            shading = normal
            rgba = np.tile(geom_rgba(model, g), (len(p), 1))
        else:
            p, normal, shading, s, rgba = _random_geom_splats(model, int(g), float(spacing), rng)
            quat = normal_quats(normal)
        parts.append((np.full(len(p), g), p, quat, s, shading, rgba))
    if not parts:
        e3 = np.zeros((0, 3))
        return FaithfulSplats(np.zeros(0, int), np.zeros(0, int), e3, np.zeros((0, 4)), e3, e3,
                              np.zeros((0, 4), np.float32))
    geom = np.concatenate([q[0] for q in parts])
    return FaithfulSplats(np.asarray(model.geom_bodyid[geom], int), geom, *(np.concatenate([q[i] for q in parts])
                                                                            for i in range(1, 5)),
                          np.concatenate([q[5] for q in parts]).astype(np.float32))


def splat_geoms(model: mujoco.MjModel, bodies: Sequence[int] | None = None,
                geom_groups: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """The visual geoms splats are made for: :func:`visual_geoms` without planes (an infinite ground is drawn
    behind the splats by the mesh renderer instead, see ``twin.py``)."""
    g = visual_geoms(model, geom_groups, bodies)
    return g[model.geom_type[g] != _T.mjGEOM_PLANE]


def budget_spacings(model: mujoco.MjModel, geoms: np.ndarray, spacings: np.ndarray, max_splats: int) -> np.ndarray:
    """``spacings`` scaled up together so that the expected splat count of :func:`faithful_splats` stays under
    ``max_splats`` (boxes are counted by their graded grids)."""
    def count(sp: np.ndarray) -> float:
        total = 0.0
        for g, s in zip(geoms, sp, strict=True):
            if int(model.geom_type[g]) == _T.mjGEOM_BOX:
                half = np.asarray(model.geom_size[g], np.float64)
                k = [len(_graded_cells(h, max(float(s), BOX_INTERIOR), float(s))[0]) for h in half]
                total += 2 * (k[0] * k[1] + k[1] * k[2] + k[0] * k[2])
            else:
                total += max(1.0, geom_area(model, int(g)) / s ** 2)
        return total

    sp = np.asarray(spacings, np.float64).copy()
    for _ in range(20):
        c = count(sp)
        if c <= max_splats:
            break
        sp *= np.sqrt(c / max_splats) * 1.02
    return sp
