"""Gaussian splats: the typed container and the standard 3DGS ``.ply`` format.

A splat set holds N anisotropic 3D gaussians with *activated* parameters: centres (metres), unit
quaternions (w, x, y, z), per-axis standard deviations (metres), opacities in (0, 1) and real spherical
harmonic colour coefficients ``sh`` of shape (N, (degree + 1)^2, 3), with ``sh[:, 0]`` the DC term; the
colour seen from direction d is ``max(0, 0.5 + sum_k sh[:, k] * Y_k(d))``.

The ``.ply`` stores the raw values 3DGS trains: ``x y z nx ny nz f_dc_0..2 f_rest_0.. opacity scale_0..2
rot_0..3`` as little-endian float32, with opacity a logit, scale a log, rot an unnormalised wxyz
quaternion and ``f_rest`` channel-major (all red coefficients of degree >= 1, then green, then blue).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SH_C0 = 0.28209479177387814  # Y_0^0


class SplatError(ValueError):
    """A splat file or array set is malformed (the message names the file and field)."""


def sh_count(degree: int) -> int:
    return (degree + 1) ** 2


def sh_degree_of(count: int) -> int:
    d = math.isqrt(count) - 1
    if d < 0 or sh_count(d) != count or d > 3:
        raise SplatError(f"{count} SH coefficients per channel is not (degree + 1)^2 for a degree 0..3")
    return d


@dataclass
class Splats:
    means: np.ndarray      # (N, 3) float32, metres
    quats: np.ndarray      # (N, 4) float32, unit (w, x, y, z)
    scales: np.ndarray     # (N, 3) float32, standard deviations along the rotated axes (metres)
    opacities: np.ndarray  # (N,) float32 in (0, 1)
    sh: np.ndarray         # (N, K, 3) float32, K = (degree + 1)^2

    def __post_init__(self) -> None:
        self.means = np.ascontiguousarray(self.means, dtype=np.float32).reshape(-1, 3)
        n = len(self.means)
        self.quats = np.ascontiguousarray(self.quats, dtype=np.float32).reshape(n, 4)
        self.scales = np.ascontiguousarray(self.scales, dtype=np.float32).reshape(n, 3)
        self.opacities = np.ascontiguousarray(self.opacities, dtype=np.float32).reshape(n)
        sh = np.asarray(self.sh, dtype=np.float32)
        if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3:
            raise SplatError(f"sh must be (N, K, 3) with N = {n}, got {sh.shape}")
        sh_degree_of(sh.shape[1])
        self.sh = np.ascontiguousarray(sh)
        norm = np.linalg.norm(self.quats, axis=1, keepdims=True)
        if n and (not np.all(np.isfinite(norm)) or norm.min() <= 0):
            raise SplatError("quats: every quaternion must be finite and non-zero")
        self.quats = (self.quats / norm).astype(np.float32)

    def __len__(self) -> int:
        return len(self.means)

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[1])

    @property
    def rgb(self) -> np.ndarray:
        """The view-independent (DC) colour in [0, 1]."""
        return np.clip(0.5 + SH_C0 * self.sh[:, 0], 0.0, 1.0)

    @classmethod
    def from_rgb(cls, means: np.ndarray, quats: np.ndarray, scales: np.ndarray, opacities: np.ndarray,
                 rgb: np.ndarray, degree: int = 0) -> "Splats":
        """Splats of a constant colour per gaussian (higher SH coefficients zero)."""
        rgb = np.asarray(rgb, dtype=np.float32).reshape(-1, 3)
        sh = np.zeros((len(rgb), sh_count(degree), 3), np.float32)
        sh[:, 0] = (rgb - 0.5) / SH_C0
        return cls(means, quats, scales, opacities, sh)

    def subset(self, index: np.ndarray) -> "Splats":
        return Splats(self.means[index], self.quats[index], self.scales[index], self.opacities[index],
                      self.sh[index])

    def with_degree(self, degree: int) -> "Splats":
        """The same splats with SH truncated or zero-padded to ``degree``."""
        k = sh_count(degree)
        sh = np.zeros((len(self), k, 3), np.float32)
        m = min(k, self.sh.shape[1])
        sh[:, :m] = self.sh[:, :m]
        return Splats(self.means, self.quats, self.scales, self.opacities, sh)

    @staticmethod
    def concat(parts: list["Splats"]) -> "Splats":
        if not parts:
            raise SplatError("nothing to concatenate")
        degree = max(p.sh_degree for p in parts)
        parts = [p.with_degree(degree) for p in parts]
        return Splats(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("means", "quats", "scales", "opacities", "sh")))

    def covariances(self) -> np.ndarray:
        """(N, 3, 3) world covariances R diag(s^2) R^T."""
        R = quat_matrices(self.quats)
        return np.einsum("nij,nj,nkj->nik", R, self.scales.astype(np.float64) ** 2, R)


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of unit (w, x, y, z) quaternions."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_quats(R: np.ndarray) -> np.ndarray:
    """(N, 4) unit (w, x, y, z) quaternions of rotation matrices (N, 3, 3) (the inverse of :func:`quat_matrices`)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    q = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(q, axis=1)  # the largest of 4 w^2, 4 x^2, 4 y^2, 4 z^2: divide by it
    out = np.empty((len(R), 4))
    s = 0.5 / np.sqrt(np.maximum(q[np.arange(len(R)), k], 1e-300))
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s21, s02, s10 = R[:, 2, 1] + R[:, 1, 2], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 0] + R[:, 0, 1]
    rows = [np.stack([q[:, 0], d21, d02, d10], 1), np.stack([d21, q[:, 1], s10, s02], 1),
            np.stack([d02, s10, q[:, 2], s21], 1), np.stack([d10, s02, s21, q[:, 3]], 1)]
    for i in range(4):
        sel = k == i
        out[sel] = rows[i][sel] * s[sel, None]
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


# ---- .ply ----------------------------------------------------------------------------------------

_BASE = ("x", "y", "z")
_TAIL = ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def read_ply(path: str | Path) -> Splats:
    """Splats from a 3DGS ``.ply`` (binary or ASCII); a malformed file raises SplatError naming it."""
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    try:
        ply = PlyData.read(str(path))
    except FileNotFoundError:
        raise SplatError(f"{path}: no such file") from None
    except (PlyParseError, ValueError, OSError, MemoryError) as e:  # bad header or data, a folder, too many rows
        raise SplatError(f"{path}: not a readable .ply ({e})") from None
    if "vertex" not in ply:
        raise SplatError(f"{path}: no 'vertex' element")
    v = ply["vertex"].data
    names = set(v.dtype.names or ())
    missing = [n for n in _BASE + ("f_dc_0", "f_dc_1", "f_dc_2") + _TAIL if n not in names]
    if missing:
        raise SplatError(f"{path}: missing vertex properties {missing} (a 3DGS .ply has x y z f_dc_* f_rest_* "
                         f"opacity scale_* rot_*)")
    rest = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]))
    if [int(n[7:]) for n in rest] != list(range(len(rest))) or len(rest) % 3:
        raise SplatError(f"{path}: f_rest_* must be f_rest_0..f_rest_(3m-1), got {len(rest)} properties")
    try:
        degree = sh_degree_of(1 + len(rest) // 3)
    except SplatError as e:
        raise SplatError(f"{path}: {e}") from None

    def col(*keys: str) -> np.ndarray:
        return np.stack([np.asarray(v[k], dtype=np.float32) for k in keys], axis=-1)

    n = len(v)
    dc = col("f_dc_0", "f_dc_1", "f_dc_2")
    k = sh_count(degree)
    sh = np.empty((n, k, 3), np.float32)
    sh[:, 0] = dc
    if rest:
        sh[:, 1:] = col(*rest).reshape(n, 3, k - 1).transpose(0, 2, 1)  # channel-major on disk
    means, logit, log_scale, rot = col(*_BASE), col("opacity")[:, 0], col("scale_0", "scale_1", "scale_2"), \
        col("rot_0", "rot_1", "rot_2", "rot_3")
    for name, a in (("x/y/z", means), ("f_dc/f_rest", sh), ("opacity", logit), ("scale", log_scale),
                    ("rot", rot)):
        bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
        if bad.any():
            raise SplatError(f"{path}: {int(bad.sum())} vertices have non-finite {name} (first: vertex "
                             f"{int(np.argmax(bad))})")
    zero = np.linalg.norm(rot, axis=1) == 0
    if zero.any():
        raise SplatError(f"{path}: vertex {int(np.argmax(zero))} has a zero rotation quaternion")
    with np.errstate(over="ignore"):
        scales = np.exp(log_scale)
        opac = 1.0 / (1.0 + np.exp(-logit.astype(np.float64)))
    return Splats(means, rot, scales, opac.astype(np.float32), sh)


def write_ply(splats: Splats, path: str | Path) -> Path:
    """Write ``splats`` as a binary little-endian 3DGS ``.ply`` (normals written as zeros); atomic."""
    from plyfile import PlyData, PlyElement

    path = Path(path)
    n, k = len(splats), splats.sh.shape[1]
    rest = [f"f_rest_{i}" for i in range(3 * (k - 1))]
    props = list(_BASE) + ["nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + rest + list(_TAIL)
    arr = np.zeros(n, dtype=[(p, "<f4") for p in props])
    for i, a in enumerate("xyz"):
        arr[a] = splats.means[:, i]
    for c in range(3):
        arr[f"f_dc_{c}"] = splats.sh[:, 0, c]
    if rest:
        flat = splats.sh[:, 1:].transpose(0, 2, 1).reshape(n, -1)
        for i, name in enumerate(rest):
            arr[name] = flat[:, i]
    op = np.clip(splats.opacities.astype(np.float64), 1e-7, 1 - 1e-7)
    arr["opacity"] = np.log(op / (1 - op))
    for i in range(3):
        arr[f"scale_{i}"] = np.log(np.maximum(splats.scales[:, i], 1e-30))
        arr[f"rot_{i}"] = splats.quats[:, i]
    arr["rot_3"] = splats.quats[:, 3]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    PlyData([PlyElement.describe(arr, "vertex")], byte_order="<").write(str(tmp))
    tmp.replace(path)
    return path
