"""Mesh -> splat: splats for assets that have no scan, from a compiled MuJoCo model. Two kinds:

- Surface samples (:func:`sample_surfaces`, :func:`splats_from_model`): every visible geom (mesh, box, sphere,
  capsule, cylinder, ellipsoid, plane clipped to a finite size) sampled area-uniformly at about one sample per
  ``spacing**2`` of surface, each a flat gaussian lying in the surface: standard deviation ~``spacing`` along the
  two tangent axes (neighbours overlap, so the surface renders closed) and ~``spacing / 10`` along the normal,
  which is the gaussian's local z axis. Registration and scan-like splat sets use them. Deterministic given
  ``seed``.
- Faithful surfels (:func:`faithful_splats`, what splat mode renders): opaque elliptical disks covering the
  triangles MuJoCo draws (:mod:`dostwins.render.tessellation`, :mod:`dostwins.render.surfels`), cut along its
  creases, each shaded from its triangle's lighting vertices as MuJoCo shades it (``lighting.Gouraud``), as fine
  as the cameras that render in splat mode see each geom (:func:`geom_spacings`, :class:`Eyes`).

Colours are the geom's effective rgba (MuJoCo's rule: the geom rgba, unless it is the default grey and the geom
has a material, then the material's rgba), modulated by the material's 2D RGB texture where the mesh has texture
coordinates. SH degree 0. Frames and units: everything is returned in the local frame of the body that owns the
geom (for body 0, the world), in metres; ``SurfaceSamples.in_world`` moves samples to the body poses of an
``MjData``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from .lighting import Gouraud, geom_materials
from .splats import Splats, matrix_quats, quat_matrices
from .surfels import SURFEL_EDGE, GeomSurfels, barycentric_gradients, triangle_surfels
from .tessellation import geom_triangles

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
BUDGET_ROUNDS = 6  # at most this many coarser rebuilds to fit a splat budget


@dataclass
class FaithfulSplats:
    """Surfels laid on the triangles MuJoCo draws for the visual geoms (:mod:`dostwins.render.surfels`), in body
    frames: rotation (wxyz; local z is the surface normal) and semi-axes of each disk, the normal interpolated from
    its triangle's vertex normals at its centre, its colour (the geom's rgba times its texture), its texture alone
    (white without one) and the Gouraud shading of its triangle (``gouraud``: lighting vertices in body frames,
    each splat's triangle corners, barycentric coordinates and gradients)."""

    body: np.ndarray     # (N,) int
    geom: np.ndarray     # (N,) int
    means: np.ndarray    # (N, 3) float64, body frame
    quats: np.ndarray    # (N, 4) float64 wxyz, body frame
    scales: np.ndarray   # (N, 3) float64 metres
    normals: np.ndarray  # (N, 3) float64 unit shading normals, body frame
    rgba: np.ndarray     # (N, 4) float32
    texture: np.ndarray  # (N, 3) float32
    gouraud: Gouraud
    vertex_geom: np.ndarray  # (K,) int: the geom of each of gouraud's vertices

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


@dataclass
class Eyes:
    """The splat cameras at the nominal pose ``data``: their centres (C, 3) in the world and radians per pixel (C,).
    A part of a geom farther from every camera than the geom's nearest seen point gets larger splats."""

    centres: np.ndarray
    pixels: np.ndarray
    data: mujoco.MjData

    def spacing(self, model: mujoco.MjModel, g: int, floor: float, cap: float) -> Callable[[np.ndarray], np.ndarray]:
        """The spacing at points in geom ``g``'s frame: :data:`PIXELS_PER_SPLAT` pixels of the camera that sees
        them finest at their distance, at least ``floor`` (the geom's spacing) and at most ``cap``."""
        pos = np.asarray(self.data.geom_xpos[g], np.float64)
        R = np.asarray(self.data.geom_xmat[g], np.float64).reshape(3, 3)

        def at(points: np.ndarray) -> np.ndarray:
            world = pos + points @ R.T
            dist = np.linalg.norm(world[:, None] - self.centres[None], axis=2)
            return np.clip(PIXELS_PER_SPLAT * (dist * self.pixels).min(axis=1), floor, max(cap, floor))

        return at


TEXTURED_EDGE = 1.0  # the longest edge of a textured geom's pieces, in spacings (each surfel takes one texel)


def geom_surfels(model: mujoco.MjModel, g: int, spacing: float, eyes: Eyes | None = None,
                 cap: float | None = None, edge: float | None = None) -> GeomSurfels:
    """The surfels of geom ``g`` at ``spacing`` in its frame (with ``eyes``: ``spacing`` where the geom is seen
    nearest, coarser farther from the cameras, up to ``cap``): pieces of the triangles MuJoCo draws it with, at most
    ``edge`` spacings long, :data:`TEXTURED_EDGE` at most for a textured mesh (:mod:`dostwins.render.surfels`)."""
    where = spacing if eyes is None else eyes.spacing(model, g, spacing, spacing if cap is None else cap)
    tri = geom_triangles(model, g)
    if tri.uv is not None and _texture_rgb(model, g, np.zeros((1, 2))) is not None:
        edge = min(SURFEL_EDGE if edge is None else edge, TEXTURED_EDGE)
    return triangle_surfels(tri, where, edge=edge)


def _geom_part(model: mujoco.MjModel, g: int, spacing: float, first_vertex: int, eyes: Eyes | None,
               cap: float | None, edge: float | None) -> dict:
    """One geom's surfels and lighting vertices in its body's frame (vertex indices from ``first_vertex``)."""
    s = geom_surfels(model, g, spacing, eyes, cap, edge)
    tri = s.drawn
    R = quat_matrices(np.asarray(model.geom_quat[g]))
    pos = np.asarray(model.geom_pos[g], np.float64)
    corners = tri.faces[s.triangle]
    normal = np.einsum("nk,nkd->nd", s.bary, tri.normals[corners])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    texture = None
    if tri.uv is not None:
        texture = _texture_rgb(model, g, np.einsum("nk,nkd->nd", s.bary, tri.uv[corners]))
    texture = np.ones((len(s), 3), np.float32) if texture is None else texture.astype(np.float32)
    rgba = geom_rgba(model, g)
    colour = np.c_[texture * rgba[:3], np.full(len(s), rgba[3])].astype(np.float32)
    grads = barycentric_gradients(tri.points, tri.faces)[s.triangle] @ R.T
    k = len(tri.points)
    return {"geom": np.full(len(s), g), "means": pos + s.means @ R.T, "quats": matrix_quats(R[None] @ s.axes),
            "scales": s.scales, "normals": normal @ R.T, "rgba": colour, "texture": texture,
            "corners": corners + first_vertex, "bary": s.bary[:, 1:], "grads": grads, "cuts": s.cuts,
            "vbody": np.full(k, int(model.geom_bodyid[g])), "vgeom": np.full(k, g), "vpoints": pos + tri.points @ R.T,
            "vnormals": tri.normals @ R.T, "vrgb": np.tile(rgba[:3], (k, 1)),
            "vmaterials": np.tile(geom_materials(model, [g]), (k, 1))}


def faithful_splats(model: mujoco.MjModel, spacings: np.ndarray, geoms: np.ndarray,
                    max_splats: int | None = None, eyes: Eyes | None = None, cap: float | None = None,
                    edge: float | None = None) -> FaithfulSplats:
    """Surfels of ``geoms`` (each at its spacing from :func:`geom_spacings`; with ``eyes``, coarser where the
    cameras are farther, up to ``cap``; pieces at most ``edge`` spacings long, default ``surfels.SURFEL_EDGE``) in
    body frames, with the Gouraud shading of the triangles MuJoCo draws them with (see
    :mod:`dostwins.render.surfels`). With ``max_splats``, all spacings grow together until the count fits; every
    drawn triangle keeps at least one surfel, so a budget below the triangle count gives one per triangle. Planes
    are not splatted (:func:`splat_geoms`)."""
    geoms = np.asarray(geoms, int)
    sp = np.asarray(spacings, np.float64).copy()
    grow = 1.0
    for _ in range(BUDGET_ROUNDS):
        parts, first = [], 0
        for g, s in zip(geoms, sp * grow, strict=True):
            parts.append(_geom_part(model, int(g), float(s), first, eyes, None if cap is None else cap * grow,
                                    edge))
            first += len(parts[-1]["vpoints"])
        count = sum(len(p["geom"]) for p in parts)
        if max_splats is None or count <= max_splats:
            break
        # about one surfel per triangle at least, the rest shrinking with the square of the spacing
        least = sum(len(np.unique(p["corners"], axis=0)) for p in parts)
        if least >= max_splats or count <= least:
            if grow >= 1e6:
                break
            grow = 1e6  # one surfel per triangle: as few as there can be
        else:
            grow *= np.sqrt((count - least) / (max_splats - least)) * 1.05
    cat = lambda key, shape: (np.concatenate([p[key] for p in parts]) if parts  # noqa: E731
                              else np.zeros((0,) + shape))
    gouraud = Gouraud(cat("vbody", ()).astype(int), cat("vpoints", (3,)), cat("vnormals", (3,)),
                      cat("vrgb", (3,)), cat("vmaterials", (3,)), cat("corners", (3,)).astype(int),
                      cat("bary", (2,)), cat("grads", (2, 3)), cat("cuts", ()).astype(int))
    geom = cat("geom", ()).astype(int)
    return FaithfulSplats(np.asarray(model.geom_bodyid[geom], int), geom, cat("means", (3,)),
                          cat("quats", (4,)), cat("scales", (3,)), cat("normals", (3,)),
                          cat("rgba", (4,)).astype(np.float32), cat("texture", (3,)).astype(np.float32), gouraud,
                          cat("vgeom", ()).astype(int))


def splat_geoms(model: mujoco.MjModel, bodies: Sequence[int] | None = None,
                geom_groups: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """The visual geoms splats are made for: :func:`visual_geoms` without planes (an infinite ground is drawn
    behind the splats by the mesh renderer instead, see ``twin.py``)."""
    g = visual_geoms(model, geom_groups, bodies)
    return g[model.geom_type[g] != _T.mjGEOM_PLANE]
