"""Real2Sim: register a scanned scene splat to the simulator, then label its gaussians by body.

``register`` estimates the similarity transform ``x_sim = scale * R @ x_scene + t`` from the splat's own
frame (a reconstruction: arbitrary origin, orientation and scale) to the sim frame (metres), from the
splat centres and surface samples of the robot at the joint configuration it had when scanned:

1. voxel downsampling of both clouds (the scene first brought to roughly sim scale by a scale guess),
2. PCA normals and FPFH-style descriptors (33-bin histograms of pair angles; the angle features are
   folded to be invariant to the sign of the normals, which a splat does not orient),
3. RANSAC over feature correspondences (3-point similarity hypotheses with an edge-length check, counted
   by agreeing correspondences); the best distinct candidates are re-ranked on the whole clouds by
   fitness x precision, since self-similar robot parts fool the count alone: the global initial guess,
4. trimmed point-to-plane ICP with a scale parameter (Gauss-Newton on 7 parameters, the sim side's
   normals), coarse to fine.

When the scale is unknown, several scale guesses (log-spaced in ``scale_range``) are tried and the one
with the best coarse fitness x precision wins. The scene may contain much more than the robot (table, clutter, the
room): every robot sample should find a scene point, not the other way round, so correspondences and
fitness are counted from the sim side.

``segment`` labels every gaussian of a registered splat with the body whose visual surface (sampled at
the pose in an ``MjData``) is nearest within a margin, cleans isolated labels with a k-NN majority vote,
and gives everything else body 0 (world / background).

Implemented with numpy and scipy's cKDTree (no Open3D: its wheel needs libusb, which CPU machines here
lack); the steps follow Rusu et al. 2009 (FPFH) and Umeyama 1991 (similarity from point pairs).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from .meshsplat import sample_surfaces
from .sh import rotate_sh
from .splats import Splats


# ---------------------------------------------------------------------------------------------- the result
@dataclass(frozen=True, eq=False)
class Registration:
    """The similarity ``x_sim = scale * R @ x_scene + t`` and how well it fits.

    ``fitness``: the fraction of sim samples with a registered scene point within the final inlier
    distance; ``rmse``: the RMS point-to-point distance (sim metres) of those inliers (sampling gaps
    included: it is not the alignment error); ``info``: diagnostics of the global step."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    fitness: float = 0.0
    rmse: float = 0.0
    info: dict = field(default_factory=dict, compare=False)

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix [[scale R, t], [0, 1]]."""
        m = np.eye(4)
        m[:3, :3] = self.scale * np.asarray(self.R)
        m[:3, 3] = self.t
        return m

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) scene-frame points -> sim frame."""
        return self.scale * np.asarray(points, np.float64) @ np.asarray(self.R).T + self.t

    def inverse(self) -> "Registration":
        Rt = np.asarray(self.R).T
        return Registration(1.0 / self.scale, Rt, -(Rt @ self.t) / self.scale, self.fitness, self.rmse)

    def apply(self, splats: Splats) -> Splats:
        """The splats moved into the sim frame: means transformed, quaternions rotated by R, scales
        multiplied by ``scale``, SH coefficients rotated by R (``sh.rotate_sh``) so view-dependent colour
        turns with the scene; opacities unchanged."""
        qr = _mat_to_quat(np.asarray(self.R))
        quats = _quat_mul(np.broadcast_to(qr, splats.quats.shape), splats.quats.astype(np.float64))
        sh = rotate_sh(splats.sh, np.asarray(self.R)) if splats.sh_degree > 0 else splats.sh
        return Splats(self.transform_points(splats.means), quats, splats.scales * self.scale, splats.opacities, sh)


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, np.float64).reshape(9))
    return q


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton products of (N, 4) wxyz quaternions."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians) of rotation matrix ``R``."""
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


# ---------------------------------------------------------------------------------------------- point clouds
def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """The centroid of the points in each occupied cube of side ``voxel`` (same units as the points)."""
    p = np.asarray(points, np.float64)
    cell = np.floor(p / voxel).astype(np.int64)
    cell -= cell.min(0)
    span = cell.max(0) + 1
    if float(np.prod(span.astype(np.float64))) < 2.0 ** 62:
        key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]  # one int64 per cell
        _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inv, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    for c in range(3):
        out[:, c] = np.bincount(inv, weights=p[:, c], minlength=len(counts))
    return out / counts[:, None]


def estimate_normals(points: np.ndarray, radius: float, k: int = 30, tree: cKDTree | None = None) -> np.ndarray:
    """(N, 3) unit normals (unoriented) from the smallest principal axis of up to ``k`` neighbours within
    ``radius``; a point with fewer than 3 neighbours gets +z."""
    p = np.asarray(points, np.float64)
    tree = tree or cKDTree(p)
    d, idx = tree.query(p, k=min(k, len(p)), distance_upper_bound=radius)
    ok = np.isfinite(d)
    idx = np.where(ok, idx, 0)
    w = ok.astype(np.float64)
    cnt = w.sum(1)
    nb = p[idx]
    mean = (nb * w[..., None]).sum(1) / cnt[:, None]
    x = (nb - mean[:, None]) * w[..., None]
    cov = np.einsum("nki,nkj->nij", x, x)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    n[cnt < 3] = [0.0, 0.0, 1.0]
    return n


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, k: int = 64, bins: int = 11,
         tree: cKDTree | None = None, chunk: int = 4096) -> np.ndarray:
    """(N, 3 * bins) fast point feature histograms with sign-invariant angles.

    For a point s and a neighbour t (d = unit(t - s), u = n_s, v = u x d, w = u x v) the features are
    |v . n_t|, |u . d| and atan2(|w . n_t|, |u . n_t|) (the usual alpha, phi, theta folded so that flipping
    either normal leaves them unchanged). SPFH = their histograms over the (up to ``k``) neighbours within
    ``radius``; FPFH = SPFH(s) + the mean of the neighbours' SPFH weighted by 1 / distance; each block
    sums to 100. Rows are processed ``chunk`` at a time to bound memory."""
    p, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    tree = tree or cKDTree(p)
    dist, idx = tree.query(p, k=min(k + 1, len(p)), distance_upper_bound=radius)
    dist, idx = dist[:, 1:], idx[:, 1:]  # drop the point itself
    ok = np.isfinite(dist) & (dist > 0)
    idx = np.where(ok, idx, 0)
    spfh = np.concatenate([_spfh(p, nrm, i, idx[i:i + chunk], ok[i:i + chunk], bins)
                           for i in range(0, len(p), chunk)])
    inv_d = np.where(ok, 1.0 / np.where(ok, dist, 1.0), 0.0)
    cnt = np.maximum(ok.sum(1, keepdims=True), 1)
    feat = spfh.copy()
    for i in range(0, len(p), chunk):
        sl = slice(i, i + chunk)
        feat[sl] += np.einsum("nk,nkf->nf", inv_d[sl], spfh[idx[sl]]) / cnt[sl]
    return _normalize_blocks(feat, bins)


def _spfh(p: np.ndarray, nrm: np.ndarray, start: int, idx: np.ndarray, ok: np.ndarray, bins: int) -> np.ndarray:
    """Simplified point feature histograms of points start..start+len(idx) (neighbours ``idx``, valid ``ok``)."""
    n = len(idx)
    src = slice(start, start + n)
    d = p[idx] - p[src, None]
    d /= np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-12)
    u = np.broadcast_to(nrm[src, None], d.shape)
    v = np.cross(u, d)
    v /= np.maximum(np.linalg.norm(v, axis=2, keepdims=True), 1e-12)
    w = np.cross(u, v)
    nt = nrm[idx]
    un = np.einsum("nkc,nkc->nk", u, nt)
    feats = (np.abs(np.einsum("nkc,nkc->nk", v, nt)), np.abs(np.einsum("nkc,nkc->nk", u, d)),
             np.arctan2(np.abs(np.einsum("nkc,nkc->nk", w, nt)), np.abs(un)) / (np.pi / 2))
    rows = np.repeat(np.arange(n), idx.shape[1])
    wts = ok.reshape(-1).astype(np.float64)
    h = np.zeros((n, 3 * bins))
    for j, f in enumerate(feats):
        b = np.minimum((f * bins).astype(np.int64), bins - 1).reshape(-1) + j * bins
        h += np.bincount(rows * 3 * bins + b, weights=wts, minlength=n * 3 * bins).reshape(n, 3 * bins)
    return _normalize_blocks(h, bins)


def _normalize_blocks(h: np.ndarray, bins: int) -> np.ndarray:
    blocks = h.reshape(len(h), -1, bins)
    s = blocks.sum(2, keepdims=True)
    return (100.0 * blocks / np.maximum(s, 1e-12)).reshape(h.shape)


# ---------------------------------------------------------------------------------------------- transforms
def umeyama(src: np.ndarray, dst: np.ndarray, with_scaling: bool = True, weights: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` for batches: src, dst (..., K, 3) -> s (...),
    R (..., 3, 3), t (..., 3). Without scaling s = 1 (rigid, Kabsch)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    w = np.ones(src.shape[:-1]) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum(-1, keepdims=True)
    ms, md = np.einsum("...k,...kc->...c", w, src), np.einsum("...k,...kc->...c", w, dst)
    xs, xd = src - ms[..., None, :], dst - md[..., None, :]
    cov = np.einsum("...k,...ki,...kj->...ij", w, xd, xs)
    U, S, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U @ Vt))
    sign = np.where(sign == 0, 1.0, sign)
    D = np.ones(S.shape)
    D[..., 2] = sign
    R = np.einsum("...ij,...j,...jk->...ik", U, D, Vt)
    if with_scaling:
        var = np.einsum("...k,...kc->...", w, xs * xs)
        s = (S * D).sum(-1) / np.maximum(var, 1e-300)
    else:
        s = np.ones(S.shape[:-1])
    t = md - s[..., None] * np.einsum("...ij,...j->...i", R, ms)
    return s, R, t


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


# ---------------------------------------------------------------------------------------------- global step
@dataclass(frozen=True, eq=False)
class Hypothesis:
    """A similarity ``dst ~ s R src + t`` and how many correspondences agree with it."""

    s: float
    R: np.ndarray
    t: np.ndarray
    inliers: int


def ransac_correspondences(src: np.ndarray, dst: np.ndarray, threshold: float, *, with_scaling: bool,
                           scale_bounds: tuple[float, float] = (0.8, 1.25), iterations: int = 20000,
                           batch: int = 2000, keep: int = 8, rng: np.random.Generator) -> list[Hypothesis]:
    """Distinct similarities ``dst ~ s R src + t`` that most correspondence pairs (src[i], dst[i]) agree
    with (|s R src + t - dst| < threshold), best first: random 3-pair hypotheses whose edge-length ratios
    are consistent and within ``scale_bounds``, counted, and the best ``keep`` of them that differ
    (after a refit on their inliers) returned. Self-similar shapes make the top count unreliable on its
    own: the caller checks the candidates against the whole clouds."""
    k = len(src)
    lo, hi = scale_bounds if with_scaling else (0.9, 1.1)
    pool: list[tuple[int, float, np.ndarray, np.ndarray]] = []
    for _ in range(max(1, iterations // batch)):
        tri = rng.integers(0, k, (batch, 3))  # repeated indices fail the edge-length check
        a, b = src[tri], dst[tri]
        la = np.linalg.norm(a - np.roll(a, 1, axis=1), axis=2)
        lb = np.linalg.norm(b - np.roll(b, 1, axis=1), axis=2)
        ratio = lb / np.maximum(la, 1e-12)
        good = (la.min(1) > 2 * threshold) & (ratio.min(1) > 0.9 * lo) & (ratio.max(1) < 1.1 * hi) & \
            (ratio.max(1) < 1.15 * ratio.min(1))
        if not good.any():
            continue
        s, R, t = umeyama(a[good], b[good], with_scaling)
        moved = s[:, None, None] * np.einsum("bij,kj->bki", R, src) + t[:, None]
        count = (np.linalg.norm(moved - dst[None], axis=2) < threshold).sum(1)
        for j in np.argsort(-count)[:20 * keep]:
            pool.append((int(count[j]), float(s[j]), R[j], t[j]))
    if not pool:
        raise RuntimeError("RANSAC found no consistent hypothesis (too few or degenerate correspondences)")
    pool.sort(key=lambda h: -h[0])
    out: list[Hypothesis] = []
    for _, s, R, t in pool[:40 * keep]:
        h = _refit(src, dst, s, R, t, threshold, with_scaling, (lo, hi))
        moved = h.s * src @ h.R.T + h.t
        if all(np.median(np.linalg.norm(moved - (o.s * src @ o.R.T + o.t), axis=1)) > threshold for o in out):
            out.append(h)
        if len(out) == keep:
            break
    return sorted(out, key=lambda h: -h.inliers)


def _refit(src: np.ndarray, dst: np.ndarray, s: float, R: np.ndarray, t: np.ndarray, threshold: float,
           with_scaling: bool, bounds: tuple[float, float]) -> Hypothesis:
    """A hypothesis refitted (Umeyama) on its inliers, three rounds."""
    for _ in range(3):
        inl = np.linalg.norm(s * src @ R.T + t - dst, axis=1) < threshold
        if inl.sum() < 3:
            break
        s, R, t = umeyama(src[inl], dst[inl], with_scaling)
        s = float(np.clip(s, *bounds))
    inl = np.linalg.norm(s * src @ R.T + t - dst, axis=1) < threshold
    return Hypothesis(float(s), R, t, int(inl.sum()))


def match_features(f_sim: np.ndarray, f_scene: np.ndarray, mutual_min: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (sim, scene) of nearest descriptors, from the sim side; mutual nearest pairs only when
    there are at least ``mutual_min`` of them."""
    _, fwd = cKDTree(f_scene).query(f_sim, k=1)
    _, back = cKDTree(f_sim).query(f_scene, k=1)
    sim_idx = np.arange(len(f_sim))
    mutual = back[fwd] == sim_idx
    if mutual.sum() >= mutual_min:
        return sim_idx[mutual], fwd[mutual]
    return sim_idx, fwd


# ---------------------------------------------------------------------------------------------- local step
def icp_similarity(scene: np.ndarray, sim: np.ndarray, sim_normals: np.ndarray, s: float, R: np.ndarray,
                   t: np.ndarray, thresholds: Sequence[float], *, with_scaling: bool = True, iterations: int = 8,
                   scene_tree: cKDTree | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP from (s, R, t): for each sim point, its nearest registered scene point
    (pairs farther than the current threshold are dropped), Gauss-Newton on rotation (3), translation (3)
    and log-scale (1) about the inliers' centroid. ``thresholds`` (sim units) are visited in order,
    ``iterations`` steps each."""
    tree = scene_tree or cKDTree(scene)
    for thr in thresholds:
        for _ in range(iterations):
            q_back = (sim - t) @ R / s  # sim points in the scene frame: one tree, over the scene
            d, j = tree.query(q_back, k=1, distance_upper_bound=thr / s)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                break
            p = s * scene[j[ok]] @ R.T + t
            q, nq = sim[ok], sim_normals[ok]
            c = q.mean(0)
            pc = p - c
            r = np.einsum("nc,nc->n", p - q, nq)
            J = np.c_[np.cross(pc, nq), nq, np.einsum("nc,nc->n", pc, nq)]
            if not with_scaling:
                J = J[:, :6]
            hub = np.minimum(1.0, (thr / 3) / np.maximum(np.abs(r), 1e-12))  # Huber weights on plane distance
            A = J.T @ (J * hub[:, None]) + 1e-9 * np.eye(J.shape[1])
            x = -np.linalg.solve(A, J.T @ (r * hub))
            Rw = _rodrigues(x[:3])
            ds = float(np.exp(x[6])) if with_scaling else 1.0
            s, R, t = s * ds, Rw @ R, c + ds * Rw @ (t - c) + x[3:6]
            if np.linalg.norm(x[:3]) < 1e-7 and np.linalg.norm(x[3:6]) < 1e-7 * thr and abs(ds - 1) < 1e-8:
                break
    return s, R, t


def _fitness(scene_tree: cKDTree, sim: np.ndarray, s: float, R: np.ndarray, t: np.ndarray, thr: float
             ) -> tuple[float, float]:
    """(fraction of sim points with a registered scene point within ``thr``, RMS distance of those)."""
    d, _ = scene_tree.query((sim - t) @ R / s, k=1, distance_upper_bound=thr / s)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean((d[ok] * s) ** 2))) if ok.any() else np.inf


def _precision(scene: np.ndarray, sim_tree: cKDTree, s: float, R: np.ndarray, t: np.ndarray, thr: float) -> float:
    """The fraction of registered scene points inside the sim cloud's box that lie within ``thr`` of it:
    low when a wrong scale squeezes a large scene into the robot's box."""
    moved = s * scene @ R.T + t
    lo, hi = sim_tree.mins, sim_tree.maxes
    inside = np.all((moved >= lo) & (moved <= hi), axis=1)
    if not inside.any():
        return 0.0
    d, _ = sim_tree.query(moved[inside], k=1, distance_upper_bound=thr)
    return float(np.isfinite(d).mean())


def _cap(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return points if len(points) <= n else points[rng.choice(len(points), n, replace=False)]


@dataclass
class _SimCloud:
    """The sim side at feature resolution: points, normals, descriptors, a tree."""

    points: np.ndarray
    normals: np.ndarray
    features: np.ndarray
    tree: cKDTree


def _sim_cloud(sim: np.ndarray, voxel: float) -> _SimCloud:
    pts = voxel_downsample(sim, voxel)
    tree = cKDTree(pts)
    nrm = estimate_normals(pts, 2.5 * voxel, tree=tree)
    return _SimCloud(pts, nrm, fpfh(pts, nrm, 5 * voxel, tree=tree), tree)


def _global_guess(scene: np.ndarray, sim: _SimCloud, g: float, voxel: float, *, with_scaling: bool,
                  iterations: int, max_points: int, rng: np.random.Generator, refine: int = 3) -> Registration | None:
    """RANSAC on descriptors with the scene pre-scaled by ``g``; its candidates ranked by fitness x
    precision on the whole clouds, the best ``refine`` polished by coarse ICP, the best of those kept
    (its ``fitness`` holds that score, which also ranks scale guesses). None when RANSAC finds nothing."""
    scene_c = _cap(voxel_downsample(scene, voxel / g) * g, max_points, rng)  # at about sim scale
    tree = cKDTree(scene_c)
    f_scene = fpfh(scene_c, estimate_normals(scene_c, 2.5 * voxel, tree=tree), 5 * voxel, tree=tree)
    i_sim, i_scene = match_features(sim.features, f_scene)
    try:
        hyps = ransac_correspondences(scene_c[i_scene], sim.points[i_sim], 1.5 * voxel, with_scaling=with_scaling,
                                      iterations=iterations, rng=rng)
    except RuntimeError:
        return None
    raw = scene_c / g
    raw_tree = cKDTree(raw)

    def score(s: float, R: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
        fit, _ = _fitness(raw_tree, sim.points, s, R, t, voxel)
        prec = _precision(raw, sim.tree, s, R, t, voxel)
        return fit * prec, fit, prec

    ranked = sorted(hyps, key=lambda h: -score(h.s * g, h.R, h.t)[0])[:refine]
    best: Registration | None = None
    for h in ranked:
        s, R, t = icp_similarity(raw, sim.points, sim.normals, h.s * g, h.R, h.t, [3 * voxel, 1.5 * voxel],
                                 with_scaling=with_scaling, scene_tree=raw_tree)
        total, fit, prec = score(s, R, t)
        if best is None or total > best.fitness:
            best = Registration(float(s), R, t, total, 0.0,
                                {"scale_guess": float(g), "ransac_inliers": h.inliers, "correspondences": len(i_sim),
                                 "coarse_fitness": fit, "coarse_precision": prec})
    return best


# ---------------------------------------------------------------------------------------------- register
def register(scene_points: np.ndarray, sim_points: np.ndarray, *, scale: float | None = None,
             scale_range: tuple[float, float] = (0.5, 2.0), with_scaling: bool = True, voxel: float | None = None,
             ransac_iterations: int = 20000, seed: int = 0, max_points: int = 40000,
             max_icp_points: int = 60000) -> Registration:
    """The similarity taking ``scene_points`` (N, 3; a splat's centres in its own frame) onto
    ``sim_points`` (M, 3; sim-frame surface samples of what the scene must contain, e.g. the robot at
    the scanned joint configuration, metres).

    ``scale``: a guess of the scene->sim scale, good to ~10% (None: try log-spaced guesses in
    ``scale_range``, 25% apart, and keep the one whose coarse alignment scores best on fitness x
    precision; with ``with_scaling=False`` the scale stays 1 and this is rigid). ``voxel`` (sim metres;
    default 1/40 of the sim cloud's bounding-box diagonal) sets the feature resolution: normals and
    descriptors use 2.5 and 5 voxels, RANSAC 1.5 voxels, ICP 3 -> 0.3 voxels, the last steps on clouds at
    voxel / 4 with the scene cropped to the sim cloud's box. Coarse clouds keep at most ``max_points``
    (random subset): crop a large scene to the robot's surroundings rather than rely on that.
    Deterministic given ``seed``."""
    scene = np.asarray(scene_points, np.float64).reshape(-1, 3)
    sim = np.asarray(sim_points, np.float64).reshape(-1, 3)
    if len(scene) < 10 or len(sim) < 10:
        raise ValueError(f"need at least 10 points on each side, got {len(scene)} scene and {len(sim)} sim")
    if voxel is None:
        voxel = float(np.linalg.norm(sim.max(0) - sim.min(0))) / 40
    rng = np.random.default_rng(seed)
    if not with_scaling:
        guesses = [1.0]
    elif scale is not None:
        guesses = [float(scale)]
    else:
        n = int(np.ceil(np.log(scale_range[1] / scale_range[0]) / np.log(1.25))) + 1
        guesses = [float(g) for g in np.geomspace(scale_range[0], scale_range[1], n)]
    sim_c = _sim_cloud(_cap(sim, 50 * max_points, rng), voxel)
    tries = [_global_guess(scene, sim_c, g, voxel, with_scaling=with_scaling, iterations=ransac_iterations,
                           max_points=max_points, rng=rng) for g in guesses]
    tries = [r for r in tries if r is not None]
    if not tries:
        raise RuntimeError("registration failed: no scale guess gave a consistent RANSAC hypothesis")
    best = max(tries, key=lambda r: r.fitness)

    # fine ICP: both clouds at voxel / 4, the scene cropped to the sim cloud's box (plus margin)
    sim_f = _cap(voxel_downsample(sim, voxel / 4), max_icp_points, rng)
    sim_fn = estimate_normals(sim_f, voxel, tree=cKDTree(sim_f))
    moved = best.transform_points(scene)
    near = np.all((moved >= sim.min(0) - 2 * voxel) & (moved <= sim.max(0) + 2 * voxel), axis=1)
    scene_f = voxel_downsample(scene[near], voxel / 4 / best.scale)
    fine_tree = cKDTree(scene_f)
    s, R, t = icp_similarity(scene_f, sim_f, sim_fn, best.scale, best.R, best.t,
                             [1.0 * voxel, 0.5 * voxel, 0.3 * voxel], with_scaling=with_scaling,
                             scene_tree=fine_tree)
    fit, rmse = _fitness(fine_tree, sim_f, s, R, t, 0.3 * voxel)
    return Registration(float(s), R, t, fit, rmse, {**best.info, "voxel": voxel, "guesses": len(guesses)})


# ---------------------------------------------------------------------------------------------- segment
def nearest_body(points: np.ndarray, model: mujoco.MjModel, data: mujoco.MjData, *, spacing: float,
                 max_distance: float = np.inf, geom_groups: Sequence[int] = (0, 1, 2),
                 bodies: Sequence[int] | None = None, seed: int = 0, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(body id (N,), distance (N,) metres) of the visual surface nearest to each sim-frame point, with the
    surface sampled every ``spacing`` at the body poses in ``data``. Each sample stands for a disc of radius
    ``spacing`` in its tangent plane, so distances are not inflated by the gaps between samples. Points with
    no surface within ``max_distance`` get body 0 and distance inf."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    body, dist = np.zeros(len(p), np.int64), np.full(len(p), np.inf)
    samples = sample_surfaces(model, spacing, geom_groups, bodies=bodies, seed=seed)
    if not len(samples) or not len(p):
        return body, dist
    sp, sn = samples.in_world(data)
    reach = max_distance + 2 * samples.spacing
    if np.isfinite(reach):  # only the samples that can be nearest to some point
        keep = np.all((sp >= p.min(0) - reach) & (sp <= p.max(0) + reach), axis=1)
        sp, sn, sb = sp[keep], sn[keep], samples.body[keep]
    else:
        sb = samples.body
    if not len(sp):
        return body, dist
    d, j = cKDTree(sp).query(p, k=min(k, len(sp)), distance_upper_bound=reach)
    d, j = d.reshape(len(p), -1), j.reshape(len(p), -1)
    found = np.isfinite(d)
    j = np.where(found, j, 0)
    off = p[:, None] - sp[j]
    normal = np.abs(np.einsum("nkc,nkc->nk", off, sn[j]))
    tangent = np.sqrt(np.maximum(np.einsum("nkc,nkc->nk", off, off) - normal ** 2, 0.0))
    disc = np.where(found, np.hypot(normal, np.maximum(tangent - samples.spacing, 0.0)), np.inf)
    best = np.argmin(disc, axis=1)
    rows = np.arange(len(p))
    dist = disc[rows, best]
    body = np.where(np.isfinite(dist), sb[j[rows, best]], 0)
    return body, dist


def majority_vote(points: np.ndarray, labels: np.ndarray, k: int = 10, radius: float = np.inf,
                  min_support: float = 0.3) -> np.ndarray:
    """Isolated labels replaced by their neighbourhood's majority: among a point's ``k`` nearest points
    within ``radius`` (itself included), if fewer than ``min_support`` of them share its label, it takes
    the most common label there. A point with no neighbour in reach keeps its label."""
    labels = np.asarray(labels)
    if k <= 1 or len(points) < 2:
        return labels.copy()
    _, idx = cKDTree(points).query(points, k=min(k, len(points)), distance_upper_bound=radius)
    found = idx < len(points)
    uniq, code = np.unique(labels, return_inverse=True)
    code = code.reshape(-1)
    n, L = len(labels), len(uniq)
    cell = np.arange(n)[:, None] * L + code[np.where(found, idx, 0)]
    votes = np.bincount(cell[found], minlength=n * L).reshape(n, L)
    own = votes[np.arange(n), code]
    return np.where(own < min_support * found.sum(1), uniq[np.argmax(votes, axis=1)], labels)


def segment(splats: Splats | np.ndarray, model: mujoco.MjModel, data: mujoco.MjData, margin: float = 0.01,
            k: int = 10, *, spacing: float | None = None, geom_groups: Sequence[int] = (0, 1, 2),
            bodies: Sequence[int] | None = None, seed: int = 0) -> np.ndarray:
    """(N,) int body ids for gaussians already in the sim frame (``Registration.apply``; or their (N, 3)
    centres): the body whose visual surface at the pose in ``data`` is nearest, if within ``margin``
    metres, else 0; then a k-NN majority vote over the centres (neighbours within 2 * margin) changes
    isolated labels (see ``majority_vote``). ``bodies`` limits the candidate bodies (default: every body
    with visual geoms; world geoms such as the table also compete, and their gaussians get 0). The
    surfaces are sampled every ``spacing`` metres (default margin / 4)."""
    means = splats.means if isinstance(splats, Splats) else np.asarray(splats, np.float64).reshape(-1, 3)
    body, dist = nearest_body(means, model, data, spacing=spacing or margin / 4, max_distance=margin,
                              geom_groups=geom_groups, bodies=bodies, seed=seed)
    labels = np.where(dist <= margin, body, 0)
    return majority_vote(means, labels, k, radius=2 * margin).astype(np.int64)
