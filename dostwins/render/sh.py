"""Real spherical harmonics of degree 0..3 in the basis and order 3DGS uses.

The colour of a splat seen along the unit direction d (from the camera to the splat centre) is
``max(0, 0.5 + sh_basis(d) @ sh)``. The rasterizer's Warp code evaluates the same constants.
"""

from __future__ import annotations

import numpy as np

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
      1.445305721320277, -0.5900435899266435)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(..., (degree + 1)^2) basis values at unit directions ``dirs`` (..., 3), float64."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = [np.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [C2[0] * x * y, C2[1] * y * z, C2[2] * (2 * zz - xx - yy), C2[3] * x * z, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [C3[0] * y * (3 * xx - yy), C3[1] * x * y * z, C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy), C3[5] * z * (xx - yy),
                C3[6] * x * (xx - 3 * yy)]
    return np.stack(out, axis=-1)


def sh_colors(sh: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(N, 3) colours of splats with coefficients ``sh`` (N, K, 3) seen along unit ``dirs`` (N, 3)."""
    degree = int(np.sqrt(sh.shape[1])) - 1
    basis = sh_basis(dirs, degree)
    return np.maximum(0.0, 0.5 + np.einsum("nk,nkc->nc", basis, np.asarray(sh, dtype=np.float64)))


# ---- rotation ------------------------------------------------------------------------------------
#
# Rotating a splat by R must turn its colour function f(d) into f'(u) = f(R^T u), so that the colour seen
# along R d after the rotation equals the colour seen along d before. Each band l (2l + 1 coefficients)
# is closed under rotation: Y_l(R^T u) = M Y_l(u) for a (2l + 1)^2 matrix M, hence the band's new
# coefficients are c' = M^T c. Band 1 is linear in d, so M^T is R with the basis' axis permutation and
# signs. For bands 2 and 3 M^T follows exactly from the basis at a fixed set of sample directions s_j:
# stacking rows B[j] = Y_l(s_j) and A[j] = Y_l(R^T s_j) gives A = B M^T, so M^T = pinv(B) A (B has full
# column rank and a condition number near 3 for the samples below).

# Y_1(d) = C1 * P d with P the signed permutation (x, y, z) -> (-y, z, -x).
_P1 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
_N_SAMPLES = 12
_CHUNK = 2048  # rotations per pass in sh_rotation


def _fibonacci_sphere(m: int) -> np.ndarray:
    """(m, 3) nearly uniform unit directions on a golden-angle spiral."""
    i = np.arange(m) + 0.5
    z = 1.0 - 2.0 * i / m
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def band_slice(deg: int) -> slice:
    """The coefficients of band ``deg`` (2 deg + 1 of them) along the K axis of an (N, K, 3) ``sh``."""
    return slice(deg * deg, (deg + 1) ** 2)


_SAMPLES = _fibonacci_sphere(_N_SAMPLES)
_BAND_PINV = {deg: np.linalg.pinv(sh_basis(_SAMPLES, 3)[:, band_slice(deg)]) for deg in (2, 3)}  # (2l+1, m)


def sh_rotation(R: np.ndarray, degree: int = 3) -> list[np.ndarray]:
    """Per-band SH rotation matrices for rotation matrices ``R`` (..., 3, 3).

    Returns ``degree + 1`` float64 arrays; entry l has shape (..., 2l + 1, 2l + 1) and maps band l's
    coefficients c (2l + 1, 3) of a splat to ``D_l @ c``, the coefficients of the same splat rotated by R
    (the colour along R d afterwards equals the colour along d before). Entry 0 is the identity (the DC
    term does not change). The matrices are orthogonal and compose: D_l(R1 R2) = D_l(R1) D_l(R2).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {R.shape}")
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    lead = R.shape[:-2]
    mats = [np.ones(lead + (1, 1))]
    if degree >= 1:
        mats.append(_P1 @ R @ _P1.T)
    if degree >= 2:
        flat = R.reshape(-1, 3, 3)
        out = {deg: np.empty((len(flat), 2 * deg + 1, 2 * deg + 1)) for deg in range(2, degree + 1)}
        for start in range(0, len(flat), _CHUNK):  # chunks keep the basis values in cache
            part = slice(start, start + _CHUNK)
            basis = sh_basis(_SAMPLES @ flat[part], degree)  # row j of the product is (R^T s_j)^T
            for deg, m in out.items():
                m[part] = _BAND_PINV[deg] @ basis[..., band_slice(deg)]
        mats += [m.reshape(lead + m.shape[1:]) for _, m in sorted(out.items())]
    return mats


def rotate_sh(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """SH coefficients ``sh`` (N, K, 3) of splats rotated by ``R``: one (3, 3) for all or (N, 3, 3).

    ``sh_colors(rotate_sh(sh, R), R @ d) == sh_colors(sh, d)``. Math in float64, result float32.
    """
    sh = np.asarray(sh)
    if sh.ndim != 3 or sh.shape[2] != 3:
        raise ValueError(f"sh must be (N, K, 3), got {sh.shape}")
    degree = int(np.sqrt(sh.shape[1])) - 1
    if degree < 0 or degree > 3 or (degree + 1) ** 2 != sh.shape[1]:
        raise ValueError(f"sh has {sh.shape[1]} coefficients per channel; expected (degree + 1)^2, degree 0..3")
    R = np.asarray(R, dtype=np.float64)
    if R.shape not in ((3, 3), (len(sh), 3, 3)):
        raise ValueError(f"R must be (3, 3) or ({len(sh)}, 3, 3), got {R.shape}")
    out = np.array(sh, dtype=np.float32)
    for deg, D in enumerate(sh_rotation(R, degree)[1:], start=1):
        band = band_slice(deg)
        out[:, band] = D @ sh[:, band].astype(np.float64)  # (2l+1, 2l+1) or (N, ...) times (N, 2l+1, 3)
    return out
