"""SH rotation: colour follows a rotated splat; band matrices are orthogonal, compose, and match R in band 1."""

from __future__ import annotations

import time

import numpy as np
import pytest

from dostwins.render.sh import band_slice, rotate_sh, sh_basis, sh_colors, sh_rotation
from dostwins.render.splats import quat_matrices


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quat_matrices(q / np.linalg.norm(q, axis=1, keepdims=True))


def random_dirs(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_colour_follows_rotation_per_splat(degree):
    rng = np.random.default_rng(degree)
    n = 500
    sh = (0.3 * rng.normal(size=(n, (degree + 1) ** 2, 3))).astype(np.float32)
    R = random_rotations(rng, n)
    d = random_dirs(rng, n)
    rotated = rotate_sh(sh, R)
    assert rotated.dtype == np.float32 and rotated.shape == sh.shape
    before = sh_colors(sh, d)
    after = sh_colors(rotated, np.einsum("nij,nj->ni", R, d))
    np.testing.assert_allclose(after, before, atol=2e-6)
    if degree:  # a rotated splat seen along the *unrotated* direction looks different
        assert np.abs(sh_colors(rotated, d) - before).max() > 0.1


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_colour_follows_one_rotation_for_all(degree):
    rng = np.random.default_rng(10 + degree)
    sh = rng.normal(size=(200, (degree + 1) ** 2, 3)).astype(np.float32)
    R = random_rotations(rng, 1)[0]
    d = random_dirs(rng, 200)
    np.testing.assert_allclose(sh_colors(rotate_sh(sh, R), d @ R.T), sh_colors(sh, d), atol=1e-5)
    np.testing.assert_allclose(rotate_sh(sh, R), rotate_sh(sh, np.broadcast_to(R, (200, 3, 3))), atol=1e-6)


@pytest.mark.parametrize("deg", [1, 2, 3])
def test_band_matrices_map_the_basis_exactly(deg):
    """Y_l(R^T u) = Y_l(u) @ D_l(R) for any u, to float64 precision (the sample fit is exact)."""
    rng = np.random.default_rng(20 + deg)
    R = random_rotations(rng, 64)
    D = sh_rotation(R, deg)[deg]
    u = random_dirs(rng, 64)
    lhs = sh_basis(np.einsum("nji,nj->ni", R, u), deg)[:, band_slice(deg)]
    rhs = np.einsum("nk,nkj->nj", sh_basis(u, deg)[:, band_slice(deg)], D)
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)


def test_band_matrices_are_orthogonal_and_compose():
    rng = np.random.default_rng(3)
    R1, R2 = random_rotations(rng, 100), random_rotations(rng, 100)
    D1, D2, D12 = sh_rotation(R1), sh_rotation(R2), sh_rotation(R1 @ R2)
    assert [m.shape for m in D12] == [(100, 1, 1), (100, 3, 3), (100, 5, 5), (100, 7, 7)]
    for deg in range(4):
        eye = np.eye(2 * deg + 1)
        np.testing.assert_allclose(D1[deg] @ np.swapaxes(D1[deg], -1, -2), np.broadcast_to(eye, D1[deg].shape),
                                   atol=1e-12)
        np.testing.assert_allclose(D12[deg], D1[deg] @ D2[deg], atol=1e-12)
    identity = sh_rotation(np.eye(3))
    for deg in range(4):
        np.testing.assert_allclose(identity[deg], np.eye(2 * deg + 1), atol=1e-12)
    # composing on the coefficients: rotate by R2, then by R1 == rotate by R1 R2
    sh = rng.normal(size=(100, 16, 3))
    np.testing.assert_allclose(rotate_sh(rotate_sh(sh, R2), R1), rotate_sh(sh, R1 @ R2), atol=1e-5)


def test_band_one_is_a_permuted_rotation():
    """Band 1 is (-y, z, -x) * C1: rotating by 90 degrees about z turns a splat bright towards +x
    into one bright towards +y."""
    R = rot_z(np.pi / 2)
    D1 = sh_rotation(R, 1)[1]
    P = np.array([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], dtype=float)
    np.testing.assert_allclose(D1, P @ R @ P.T, atol=1e-15)
    sh = np.zeros((1, 4, 3), np.float32)
    sh[0, 3] = -1.0  # the -C1 x basis function: colour 0.5 + C1 * x, brightest along +x
    rotated = rotate_sh(sh, R)
    np.testing.assert_allclose(rotated[0, :, 0], [0.0, -1.0, 0.0, 0.0], atol=1e-7)  # now -C1 y: along +y
    y = np.array([[0.0, 1.0, 0.0]])
    assert sh_colors(rotated, y)[0, 0] == pytest.approx(0.5 + 0.4886025119029199, abs=1e-6)


def test_rotation_about_z_turns_band_two_by_twice_the_angle():
    """About z, the band-2 pair (xy, x^2 - y^2) turns by 2 theta; the z-symmetric term does not change."""
    theta = 0.3
    D2 = sh_rotation(rot_z(theta), 2)[2]
    assert D2[2, 2] == pytest.approx(1.0, abs=1e-12)  # 3z^2 - 1 is invariant about z
    pair = D2[np.ix_([0, 4], [0, 4])]
    np.testing.assert_allclose(np.abs(pair), np.abs([[np.cos(2 * theta), np.sin(2 * theta)],
                                                     [np.sin(2 * theta), np.cos(2 * theta)]]), atol=1e-12)


def test_many_rotations_at_once_is_fast():
    rng = np.random.default_rng(4)
    R = random_rotations(rng, 64 * 40).reshape(64, 40, 3, 3)  # nworld x nbody
    start = time.perf_counter()
    mats = sh_rotation(R)
    elapsed = time.perf_counter() - start
    assert mats[3].shape == (64, 40, 7, 7)
    np.testing.assert_allclose(mats[3][5, 7], sh_rotation(R[5, 7])[3], atol=1e-14)
    assert elapsed < 0.5, f"{elapsed:.3f} s for 2560 rotations"


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="R must be"):
        sh_rotation(np.eye(4))
    with pytest.raises(ValueError, match="degree"):
        sh_rotation(np.eye(3), 4)
    with pytest.raises(ValueError, match="sh must be"):
        rotate_sh(np.zeros((5, 4)), np.eye(3))
    with pytest.raises(ValueError, match="coefficients"):
        rotate_sh(np.zeros((5, 5, 3)), np.eye(3))
    with pytest.raises(ValueError, match="R must be"):
        rotate_sh(np.zeros((5, 4, 3)), np.tile(np.eye(3), (4, 1, 1)))
