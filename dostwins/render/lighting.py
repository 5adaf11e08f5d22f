"""MuJoCo's lighting model, for the splats made from meshes: the lights as rows the rasterizer reads, the geoms'
materials, and a NumPy reference of the shading the rasterizer computes per splat and view.

MuJoCo's OpenGL renderer lights with OpenGL's fixed-function model (``render_gl3.c``: local viewer, one-sided,
colour material = the geom's rgba for ambient and diffuse, specular = the geom's ``specular``, exponent =
``shininess * 128``, emission = ``emission * rgba``). For every light (the headlight first when active: directional
along the camera's forward axis), a surface point with unit normal n seen from the eye gets

    att * spot * (ambient * rgb + max(n.L, 0) * diffuse * rgb + [n.L > 0] max(n.H, 0)^exponent * specular * spec)

with L the unit vector towards the light (``-dir`` for a directional light), H = normalize(L + V), V the unit
vector towards the eye, att = 1 / (a0 + a1 d + a2 d^2) and spot = max(-L.dir, 0)^exponent inside the cutoff cone
(0 outside) for a spot light (1 and 1 for a directional one); the sum plus ``emission * rgb`` (plus 0.3 * rgb when
the scene has no light at all) is clamped to [0, 1] per channel. MuJoCo evaluates this at the vertices of the
triangles it draws and interpolates the colours across each triangle (Gouraud shading); :class:`Gouraud` holds
such vertices and, per splat, the triangle it lies on, so that the rasterizer shades splats the same way (splats
without one are lit at their own centre). Importing this module does not load MuJoCo (the rasterizer reads its
constants).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the rasterizer reads this module's constants without loading MuJoCo
    import mujoco

# one light: its kind, world position, unit world direction (where the light travels), ambient, diffuse and
# specular colours, attenuation (a0, a1, a2), cosine of the spot cutoff (-1: no cone) and spot exponent
L_KIND, L_POS, L_DIR, L_AMB, L_DIFF, L_SPEC, L_ATT, L_COSCUT, L_EXP = 0, 1, 4, 7, 10, 13, 16, 19, 20
LIGHT_FIELDS = 21
KIND_POSITIONAL, KIND_DIRECTIONAL, KIND_HEADLIGHT = 0.0, 1.0, 2.0  # the headlight follows each view's camera
# one material: specular, OpenGL shininess exponent (MuJoCo's shininess * 128), emission
M_SPEC, M_SHINE, M_EMIT = 0, 1, 2
NO_LIGHT_AMBIENT = 0.3  # MuJoCo's global ambient when a scene has no light (not even the headlight)
# what MuJoCo draws a geom without a material with (mjv_updateScene's defaults)
DEFAULT_SPECULAR, DEFAULT_SHININESS, DEFAULT_EMISSION = 0.5, 0.5, 0.0


def light_rows(model: mujoco.MjModel, data: mujoco.MjData | None = None) -> tuple[np.ndarray, float]:
    """(rows (L, LIGHT_FIELDS) float32, global ambient): the headlight (if active) and every active light of the
    model at the poses of ``data`` (``light_xpos``/``light_xdir``; the model's ``light_pos``/``light_dir``
    without data), in the order MuJoCo's renderer uses."""
    import mujoco

    rows = []
    head = model.vis.headlight
    if head.active:
        r = np.zeros(LIGHT_FIELDS)
        r[L_KIND] = KIND_HEADLIGHT
        r[L_AMB:L_AMB + 3], r[L_DIFF:L_DIFF + 3], r[L_SPEC:L_SPEC + 3] = head.ambient, head.diffuse, head.specular
        r[L_ATT:L_ATT + 3] = (1.0, 0.0, 0.0)
        r[L_COSCUT] = -1.0
        rows.append(r)
    pos = np.asarray(data.light_xpos if data is not None else model.light_pos, np.float64).reshape(-1, 3)
    dirs = np.asarray(data.light_xdir if data is not None else model.light_dir, np.float64).reshape(-1, 3)
    directional = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    spot = int(mujoco.mjtLightType.mjLIGHT_SPOT)
    for i in range(model.nlight):
        if not model.light_active[i]:
            continue
        r = np.zeros(LIGHT_FIELDS)
        kind = int(model.light_type[i])
        r[L_KIND] = KIND_DIRECTIONAL if kind == directional else KIND_POSITIONAL
        r[L_POS:L_POS + 3] = pos[i]
        r[L_DIR:L_DIR + 3] = dirs[i] / max(float(np.linalg.norm(dirs[i])), 1e-9)
        r[L_AMB:L_AMB + 3] = model.light_ambient[i]
        r[L_DIFF:L_DIFF + 3] = model.light_diffuse[i]
        r[L_SPEC:L_SPEC + 3] = model.light_specular[i]
        r[L_ATT:L_ATT + 3] = model.light_attenuation[i] if kind != directional else (1.0, 0.0, 0.0)
        cut = float(model.light_cutoff[i])
        r[L_COSCUT] = np.cos(np.radians(cut)) if kind == spot and cut < 180.0 else -1.0
        r[L_EXP] = float(model.light_exponent[i]) if kind == spot else 0.0
        rows.append(r)
    ambient = 0.0 if rows else NO_LIGHT_AMBIENT
    return np.asarray(rows, np.float32).reshape(-1, LIGHT_FIELDS), ambient


def geom_materials(model: mujoco.MjModel, geoms: Sequence[int] | np.ndarray) -> np.ndarray:
    """(G, 3) float32 specular, shininess exponent and emission MuJoCo draws each geom with: its material's,
    or the defaults for a geom without one."""
    geoms = np.asarray(geoms, np.int64).reshape(-1)
    out = np.tile(np.array([DEFAULT_SPECULAR, DEFAULT_SHININESS * 128.0, DEFAULT_EMISSION], np.float32),
                  (len(geoms), 1))
    mat = np.asarray(model.geom_matid, np.int64)[geoms]
    has = mat >= 0
    out[has, M_SPEC] = model.mat_specular[mat[has]]
    out[has, M_SHINE] = 128.0 * model.mat_shininess[mat[has]]
    out[has, M_EMIT] = model.mat_emission[mat[has]]
    return out


def shade(rgb: np.ndarray, points: np.ndarray, normals: np.ndarray, materials: np.ndarray, rows: np.ndarray,
          ambient: float, eye: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """(N, 3) lit colours in [0, 1] of surface points (world frame) with colours ``rgb``, unit ``normals``,
    ``materials`` (N, 3), lit by ``rows`` (:func:`light_rows`) and seen from ``eye`` looking along ``forward``
    (the headlight's direction). The rasterizer's per-splat shading, in float64."""
    rgb, p, n = (np.asarray(x, np.float64) for x in (rgb, points, normals))
    mat = np.asarray(materials, np.float64)
    view = np.asarray(eye, np.float64) - p
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    out = rgb * (mat[:, M_EMIT:M_EMIT + 1] + ambient)
    for r in np.asarray(rows, np.float64):
        if r[L_KIND] == KIND_POSITIONAL:
            to = r[L_POS:L_POS + 3] - p
            dist = np.linalg.norm(to, axis=1, keepdims=True)
            L = to / np.maximum(dist, 1e-12)
            att = 1.0 / (r[L_ATT] + r[L_ATT + 1] * dist + r[L_ATT + 2] * dist ** 2)
            if r[L_COSCUT] > -1.0:
                c = -(L @ r[L_DIR:L_DIR + 3])[:, None]
                att = att * np.where(c >= r[L_COSCUT], np.maximum(c, 0.0) ** r[L_EXP], 0.0)
        else:
            d = np.asarray(forward, np.float64) if r[L_KIND] == KIND_HEADLIGHT else r[L_DIR:L_DIR + 3]
            L = np.tile(-d / np.linalg.norm(d), (len(p), 1))
            att = np.ones((len(p), 1))
        ndl = np.sum(n * L, axis=1, keepdims=True)
        h = L + view
        h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
        ndh = np.maximum(np.sum(n * h, axis=1, keepdims=True), 0.0)
        spec = np.where(ndl > 0, ndh ** mat[:, M_SHINE:M_SHINE + 1], 0.0) * mat[:, M_SPEC:M_SPEC + 1]
        out += att * (rgb * (r[L_AMB:L_AMB + 3] + np.maximum(ndl, 0.0) * r[L_DIFF:L_DIFF + 3])
                      + spec * r[L_SPEC:L_SPEC + 3])
    return np.clip(out, 0.0, 1.0)


@dataclass
class Gouraud:
    """Gouraud shading of splats lying on triangles: the lighting vertices (each in its body's frame, with the
    normal MuJoCo shades it with, the colour material (its geom's rgb) and material) and, per splat, the three
    vertices of its triangle, the barycentric coordinates of vertices 1 and 2 at the splat's centre and their
    gradients in the body frame (per metre). A splat's colour is its own (a texture; white without one) times the
    interpolation of the vertices' lit colours at the pixel's point on the triangle. ``corners`` -1: not on a
    triangle (lit at its centre, as splats without Gouraud). ``cuts``: the triangle's edges the splat is cut
    along (bit e: edge e, from corner e to corner e + 1; the surface's creases and boundaries), so it ends where
    the triangle does."""

    body: np.ndarray       # (K,) int
    points: np.ndarray     # (K, 3) float
    normals: np.ndarray    # (K, 3) float, unit
    rgb: np.ndarray        # (K, 3) float in [0, 1]
    materials: np.ndarray  # (K, 3) float: specular, exponent, emission
    corners: np.ndarray    # (N, 3) int
    bary: np.ndarray       # (N, 2) float
    grads: np.ndarray      # (N, 2, 3) float
    cuts: np.ndarray       # (N,) int, bits 0..2

    def __post_init__(self) -> None:
        k, n = len(self.points), len(self.corners)
        for name, shape in (("body", (k,)), ("normals", (k, 3)), ("rgb", (k, 3)), ("materials", (k, 3)),
                            ("corners", (n, 3)), ("bary", (n, 2)), ("grads", (n, 2, 3)), ("cuts", (n,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Gouraud.{name} must be {shape}, got {np.shape(getattr(self, name))}")
        if n and (np.max(self.corners) >= k or np.any((self.corners < 0) & (self.corners[:, :1] >= 0))):
            raise ValueError(f"Gouraud.corners must index the {k} vertices (a row of -1: no triangle)")

    def subset(self, index: np.ndarray) -> "Gouraud":
        """The same vertices for the splats ``index``."""
        return Gouraud(self.body, self.points, self.normals, self.rgb, self.materials, self.corners[index],
                       self.bary[index], self.grads[index], self.cuts[index])

    def lit_vertices(self, xpos: np.ndarray, xmat: np.ndarray, rows: np.ndarray, ambient: float, eye: np.ndarray,
                     forward: np.ndarray) -> np.ndarray:
        """(K, 3) the vertices' lit colours at the body poses ``xpos`` (nbody, 3) / ``xmat`` (nbody, 9), seen from
        ``eye`` looking along ``forward`` (:func:`shade`)."""
        R = np.asarray(xmat, np.float64).reshape(-1, 3, 3)[self.body]
        p = np.asarray(xpos, np.float64)[self.body] + np.einsum("kij,kj->ki", R, self.points)
        n = np.einsum("kij,kj->ki", R, self.normals)
        return shade(self.rgb, p, n, self.materials, rows, ambient, eye, forward)

    def at_centres(self, lit: np.ndarray) -> np.ndarray:
        """(N, 3) the interpolated colours ``lit`` (K, 3) at the splats' centres (NaN where no triangle)."""
        c = np.maximum(self.corners, 0)
        b1, b2 = self.bary[:, :1], self.bary[:, 1:]
        out = (1.0 - b1 - b2) * lit[c[:, 0]] + b1 * lit[c[:, 1]] + b2 * lit[c[:, 2]]
        out[self.corners[:, 0] < 0] = np.nan
        return out
