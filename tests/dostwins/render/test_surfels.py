"""Surfels on drawn triangles: pieces no longer than asked whose ellipses cover their triangle without a gap, the
barycentric data Gouraud shading reads, and the edges they are cut along (creases, boundaries, and the edges from
a vertex on one)."""

from __future__ import annotations

import numpy as np

from dostwins.render.surfels import MARGIN, barycentric_gradients, bisect, cut_edges, triangle_surfels
from dostwins.render.tessellation import Triangles, box_triangles

RNG = np.random.default_rng(3)
# a fan of triangles of many shapes (one very skinny), not coplanar, and an open boundary all round
FAN = Triangles(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.05, 0.08, 0.01], [-0.04, 0.06, 0.03],
                          [-0.07, -0.002, 0.0], [0.02, -0.09, -0.02]]),
                np.tile([0.0, 0.0, 1.0], (6, 1)), np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 5, 1]]),
                None)


def _inside(s, index: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P, S) whether each point lies in each of the surfels ``index``' ellipses (local x, y semi-axes)."""
    rel = points[:, None] - s.means[index][None]
    local = np.einsum("sdk,psd->psk", s.axes[index], rel)
    return (local[..., 0] / s.scales[index, 0]) ** 2 + (local[..., 1] / s.scales[index, 1]) ** 2 <= 1.0 + 1e-9


def test_pieces_cover_their_triangle_and_are_no_longer_than_asked():
    spacing = 0.004
    for tri in (FAN, box_triangles(np.array([0.05, 0.02, 0.01]), 4)):
        s = triangle_surfels(tri, spacing, edge=3.0)
        parent, B = bisect(tri, 3.0 * spacing)
        corners = np.einsum("mkj,mjd->mkd", B, tri.points[tri.faces][parent])
        assert np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2).max() <= 3.0 * spacing + 1e-12
        assert len(s) == len(parent) > 2 * len(tri.faces)
        for f in range(len(tri.faces)):
            mine = np.flatnonzero(s.triangle == f)
            w = RNG.dirichlet(np.ones(3), 400)
            points = w @ tri.points[tri.faces[f]]
            assert _inside(s, mine, points).any(axis=1).all(), f  # no pinhole
            np.testing.assert_allclose(s.bary[mine].sum(axis=1), 1.0)
            assert s.bary[mine].min() > 0.0  # centres inside their triangle
        np.testing.assert_allclose(np.linalg.norm(s.axes, axis=1), 1.0)  # orthonormal frames, z the face normal
        np.testing.assert_allclose(np.einsum("nd,nd->n", s.axes[:, :, 2], tri.face_normals()[s.triangle]), 1.0)


def test_a_triangle_small_enough_is_one_surfel_through_its_corners():
    s = triangle_surfels(FAN, 1.0)
    assert len(s) == len(FAN.faces)
    for f in range(len(FAN.faces)):
        corners = FAN.points[FAN.faces[f]]
        rel = np.einsum("dk,pd->pk", s.axes[f], corners - s.means[f])
        np.testing.assert_allclose((rel[:, 0] / s.scales[f, 0]) ** 2 + (rel[:, 1] / s.scales[f, 1]) ** 2,
                                   1.0 / MARGIN ** 2, rtol=1e-9)
        np.testing.assert_allclose(s.means[f], corners.mean(axis=0))


def test_barycentric_gradients_give_the_coordinates_anywhere_on_the_triangle():
    grads = barycentric_gradients(FAN.points, FAN.faces)
    for f, face in enumerate(FAN.faces):
        w = RNG.dirichlet(np.ones(3), 50)
        p = w @ FAN.points[face]
        np.testing.assert_allclose((p - FAN.points[face[0]]) @ grads[f].T, w[:, 1:], atol=1e-12)


def test_cuts_follow_creases_boundaries_and_their_vertices():
    """On a box face of 4 x 4 quads, the triangles along the face's edges or touching them are cut there, the 8
    triangles of the 4 inner quads are not cut at all; an open fan is cut along its rim and the spokes from it."""
    box = box_triangles(np.array([0.05, 0.02, 0.01]), 4)
    cut = cut_edges(box)
    p = box.points[box.faces]
    on_rim = np.isclose(np.abs(p), [0.05, 0.02, 0.01]).sum(axis=2) >= 2  # corners on two faces: an edge
    boundary = on_rim & np.roll(on_rim, -1, axis=1)
    assert np.array_equal(cut & boundary, boundary)  # every edge on the box's edges is cut
    untouched = ~on_rim.any(axis=1)
    assert untouched.sum() == 6 * 8 and not cut[untouched].any()
    assert cut[~untouched].all(axis=1).sum() > 0
    fan = cut_edges(FAN)
    assert fan.all()  # every spoke starts at a rim vertex
    s = triangle_surfels(FAN, 0.004)
    assert np.all(s.cuts == 7)
