"""Surfels that cover the triangles MuJoCo draws, so a splat render of a geom is its mesh render.

A surfel is a flat elliptical disk with a hard edge (the rasterizer draws it opaque and keeps, per pixel, the one
whose plane is nearest: a z-buffer, as OpenGL draws triangles). Its ``scales`` are the disk's semi-axes along its
local x and y; local z is the normal, with a thickness of :data:`THICKNESS` x the smaller semi-axis.

Each drawn triangle of a geom (:func:`tessellation.geom_triangles`; a box face's quads included) is cut by
longest-edge bisection until no edge is longer than :data:`SURFEL_EDGE` spacings (a spacing is about a pixel where
a camera sees the geom nearest). Each piece becomes the smallest ellipse through its three corners (its Steiner
circumellipse, centred on its centroid), enlarged by :data:`MARGIN`: the pieces' ellipses cover the triangle
without a gap and overlap their neighbours. Where the surface has a sharp edge (a crease, faces meeting at more
than :data:`CREASE_DEGREES`, or an open boundary) an ellipse would overshoot it by up to a third of its piece's
height, so every piece of a triangle is also cut along the triangle's crease and boundary edges, and along its
edges from a vertex on a crease (clip lines, as surface splatting keeps sharp features): the outline of the splats
is then the outline of the mesh.

Every surfel keeps the drawn triangle it lies on: the triangle's three lighting vertices, the barycentric
coordinates of the centre and their gradients (``lighting.Gouraud``), so that it is shaded as MuJoCo shades the
triangle, its colour varying linearly across the disk. Positions are in the geom's frame here; ``meshsplat``
moves them to body frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .tessellation import Triangles

SURFEL_EDGE = 12.0  # the longest edge of a piece of a triangle, in spacings (a spacing is a pixel where seen nearest)
CREASE_DEGREES = 10.0  # faces meeting at a larger angle make a crease
MARGIN = 1.03  # surfels are this much larger than the ellipse through their piece's corners (no pinholes)
THICKNESS = 0.01  # a surfel's thickness (along its normal) in units of its smaller semi-axis
MAX_LEVELS = 48  # bisection rounds at most (each halves the pieces that are too long)


@dataclass
class GeomSurfels:
    """The surfels of one geom, in its frame, and the drawn triangles they shade from."""

    means: np.ndarray     # (N, 3)
    axes: np.ndarray      # (N, 3, 3) rotation matrices: columns local x, y and the normal z
    scales: np.ndarray    # (N, 3) semi-axes x, y and the thickness
    triangle: np.ndarray  # (N,) index of the drawn triangle the centre lies on
    bary: np.ndarray      # (N, 3) barycentric coordinates of the centre in that triangle
    cuts: np.ndarray      # (N,) int: bit e set: cut along edge e (corners e, e+1) of that triangle
    drawn: Triangles      # the geom's drawn triangles

    def __len__(self) -> int:
        return len(self.means)


def barycentric_gradients(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 2, 3) gradients of the barycentric coordinates of vertices 1 and 2 within each triangle's plane."""
    p = points[faces]
    E = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2)  # (F, 3, 2)
    gram = np.einsum("fki,fkj->fij", E, E)
    det = gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] ** 2
    inv = np.stack([np.stack([gram[:, 1, 1], -gram[:, 0, 1]], 1), np.stack([-gram[:, 0, 1], gram[:, 0, 0]], 1)], 1)
    inv /= np.maximum(det, 1e-300)[:, None, None]
    return np.einsum("fij,fkj->fik", inv, E)


def _position_ids(tri: Triangles) -> np.ndarray:
    """(F, 3) ids of the faces' corner positions: corners at the same point share one."""
    _, pid = np.unique(tri.points, axis=0, return_inverse=True)
    return pid.reshape(-1)[tri.faces]


def crease_edges(tri: Triangles, degrees: float | None = None) -> np.ndarray:
    """(F, 3) bool: edge k of face f (corners k, k+1) is a crease (its two faces meet at more than ``degrees``,
    default :data:`CREASE_DEGREES`) or lies on an open boundary (one face, or more than two). Corners at the same
    position count as one vertex."""
    degrees = CREASE_DEGREES if degrees is None else degrees
    f = _position_ids(tri)
    pid = f
    a, b = f, np.roll(f, -1, axis=1)
    key = np.minimum(a, b).astype(np.int64) * (int(pid.max()) + 1) + np.maximum(a, b)
    flat = key.ravel()
    order = np.argsort(flat, kind="stable")
    sk = flat[order]
    start = np.r_[True, sk[1:] != sk[:-1]]
    group = np.cumsum(start) - 1
    size = np.bincount(group)
    out = np.ones(flat.shape, bool)
    normal = tri.face_normals()
    pairs = np.flatnonzero(size == 2)
    first = order[np.flatnonzero(start)][pairs]
    second = order[np.flatnonzero(start)[pairs] + 1]
    cos = np.sum(normal[first // 3] * normal[second // 3], axis=1)
    smooth = cos > np.cos(np.radians(degrees))
    out[first[smooth]] = False
    out[second[smooth]] = False
    return out.reshape(-1, 3)


def cut_edges(tri: Triangles, degrees: float | None = None) -> np.ndarray:
    """(F, 3) bool: the edges a triangle's surfels are cut along: its creases and boundary edges
    (:func:`crease_edges`), and its edges from a vertex on one (a surfel there would otherwise overshoot the
    crease past the vertex)."""
    crease = crease_edges(tri, degrees)
    f = _position_ids(tri)
    on = np.zeros(int(f.max(initial=-1)) + 1, bool)
    on[f[crease]] = True
    on[np.roll(f, -1, axis=1)[crease]] = True
    return crease | on[f] | on[np.roll(f, -1, axis=1)]


def _steiner(corners: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centres, rotation matrices, scales) of the Steiner circumellipses of triangles (M, 3 corners, 3)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    g = (a + b + c) / 3.0
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    f1, f2 = a - g, (b - c) / np.sqrt(3.0)  # conjugate semi-diameters
    e1 = f1 / np.maximum(np.linalg.norm(f1, axis=1, keepdims=True), 1e-300)
    e2 = np.cross(n, e1)
    x1, x2, y2 = np.linalg.norm(f1, axis=1), np.sum(f2 * e1, axis=1), np.sum(f2 * e2, axis=1)
    sxx, sxy, syy = x1 ** 2 + x2 ** 2, x2 * y2, y2 ** 2  # the ellipse's second moments in (e1, e2)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    mid, rad = 0.5 * (sxx + syy), np.sqrt((0.5 * (sxx - syy)) ** 2 + sxy ** 2)
    u = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    s1, s2 = np.sqrt(mid + rad) * margin, np.sqrt(np.maximum(mid - rad, 0.0)) * margin
    R = np.stack([u, np.cross(n, u), n], axis=2)
    return g, R, np.stack([s1, s2, THICKNESS * s2], axis=1)


def bisect(tri: Triangles, max_edge: float | Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Longest-edge bisection of the triangles until no piece has an edge longer than ``max_edge`` (metres, or a
    function of the pieces' centroids (M, 3) giving each its own). Returns (parent triangle (M,), corner
    barycentrics (M, 3 corners, 3)); pieces keep their triangle's winding."""
    F = len(tri.faces)
    parent = np.arange(F)
    B = np.tile(np.eye(3), (F, 1, 1))
    verts = tri.points[tri.faces]  # (F, 3, 3)
    done_parent, done_B = [], []
    for _ in range(MAX_LEVELS):
        if not len(parent):
            break
        P = np.einsum("mkj,mjd->mkd", B, verts[parent])
        edge = np.linalg.norm(P[:, [1, 2, 0]] - P, axis=2)  # edge k: corners k -> k+1
        limit = max_edge(P.mean(axis=1)) if callable(max_edge) else max_edge
        split = edge.max(axis=1) > limit
        done_parent.append(parent[~split])
        done_B.append(B[~split])
        parent, B, k = parent[split], B[split], np.argmax(edge[split], axis=1)
        rows = np.arange(len(parent))
        c0, c1, c2 = B[rows, k], B[rows, (k + 1) % 3], B[rows, (k + 2) % 3]
        m = 0.5 * (c0 + c1)
        parent = np.concatenate([parent, parent])
        B = np.concatenate([np.stack([c0, m, c2], axis=1), np.stack([m, c1, c2], axis=1)])
    if len(parent):  # pieces still too long after MAX_LEVELS rounds: kept as they are
        done_parent.append(parent)
        done_B.append(B)
    return np.concatenate(done_parent), np.concatenate(done_B)


def triangle_surfels(tri: Triangles, spacing: float | Callable[[np.ndarray], np.ndarray],
                     margin: float | None = None, edge: float | None = None) -> GeomSurfels:
    """Surfels covering ``tri``: pieces at most ``edge`` (default :data:`SURFEL_EDGE`) spacings long (``spacing``
    in metres, or a function of points (M, 3) in the frame of ``tri`` giving the spacing there), each its Steiner
    circumellipse, cut along its triangle's crease and boundary edges."""
    edge = SURFEL_EDGE if edge is None else edge
    p = tri.points[tri.faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    keep = np.flatnonzero(area > 1e-12 * max(float(area.max(initial=0.0)), 1e-300))  # no degenerate triangles
    kept = Triangles(tri.points, tri.normals, tri.faces[keep], tri.uv)
    cuts = cut_edges(kept) @ np.array([1, 2, 4])
    parent, B = bisect(kept, (lambda x: edge * spacing(x)) if callable(spacing) else edge * spacing)
    corners = np.einsum("mkj,mjd->mkd", B, p[keep[parent]])
    g, R, s = _steiner(corners, MARGIN if margin is None else margin)
    return GeomSurfels(g, R, s, keep[parent], B.mean(axis=1), cuts[parent], tri)
