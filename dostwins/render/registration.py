"""Real2Sim: register a scanned scene splat to the simulator, then label its gaussians by body.

``register`` estimates the similarity transform ``x_sim = scale * R @ x_scene + t`` from the splat's own
frame (a reconstruction: arbitrary origin, orientation and scale) to the sim frame (metres), from the
splat centres and surface samples of the robot at the joint configuration it had when scanned. The
point-cloud work is Open3D's (``open3d.pipelines.registration``):

1. voxel downsampling of both clouds (the scene first brought to roughly sim scale by a scale guess),
   normals (PCA over a hybrid radius / k-NN neighbourhood) and FPFH descriptors,
2. RANSAC over mutual feature correspondences with edge-length and distance checkers (rigid: the scale
   guess is close enough for three points to agree), then coarse ICP (point-to-point, with scaling):
   the global initial guess,
3. fine ICP, point-to-point with scaling (Umeyama) coarse to fine on clouds at voxel / 4, then one
   rigid point-to-plane pass against the scene's normals.

Open3D does not know that the scene holds much more than the robot (table, clutter, the room), nor the
scale, so two things are done here. The robot is always the *source* cloud: every robot sample should
find a scene point, not the other way round, so correspondences and fitness are counted from the sim
side. And when the scale is unknown, several scale guesses (log-spaced in ``scale_range``) are tried,
each through steps 1-2; the winner is the one whose coarse alignment scores best on fitness x precision
on the whole clouds (precision: the share of registered scene points inside the robot's box that lie on
the robot, low when a wrong scale squeezes clutter onto it; self-similar robot parts fool fitness alone).

``segment`` labels every gaussian of a registered splat with the body whose visual surface (sampled at
the pose in an ``MjData``) is nearest within a margin, cleans isolated labels with a k-NN majority vote,
and gives everything else body 0 (world / background).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .meshsplat import sample_surfaces
from .sh import rotate_sh
from .splats import Splats

_o3dreg = o3d.pipelines.registration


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

    @classmethod
    def from_matrix(cls, m: np.ndarray, fitness: float = 0.0, rmse: float = 0.0, info: dict | None = None
                    ) -> "Registration":
        """The similarity of a 4x4 matrix [[scale R, t], [0, 1]] (scale = cube root of the determinant,
        R the nearest rotation to the rest)."""
        m = np.asarray(m, np.float64)
        scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"not a similarity (determinant {scale ** 3:g}): {m.tolist()}")
        U, _, Vt = np.linalg.svd(m[:3, :3] / scale)
        return cls(scale, U @ Vt, m[:3, 3].copy(), fitness, rmse, dict(info or {}))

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


# ---------------------------------------------------------------------------------------------- Open3D steps
def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64).reshape(-1, 3)))


def _cap(cloud: o3d.geometry.PointCloud, n: int) -> o3d.geometry.PointCloud:
    """A random subset of at most ``n`` points (Open3D's generator, seeded by ``register``)."""
    return cloud.random_down_sample(n / len(cloud.points)) if len(cloud.points) > n else cloud


def _fpfh(cloud: o3d.geometry.PointCloud, voxel: float) -> o3d.pipelines.registration.Feature:
    """Normals on ``cloud`` (PCA of up to 30 neighbours within 2.5 voxels) and its FPFH descriptors (up to
    100 neighbours within 5 voxels)."""
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    return _o3dreg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


def _matrix_scale(m: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(m[:3, :3])))


def _precision(scene: o3d.geometry.PointCloud, sim: o3d.geometry.PointCloud, sim_to_scene: np.ndarray,
               thr: float) -> float:
    """The fraction of scene points, moved into the sim frame, that lie inside the sim cloud's box and within
    ``thr`` of it, out of those inside the box: low when a wrong scale squeezes a large scene into the
    robot's box."""
    m = np.linalg.inv(sim_to_scene)
    moved = np.asarray(scene.points) @ m[:3, :3].T + m[:3, 3]
    inside = np.all((moved >= sim.get_min_bound()) & (moved <= sim.get_max_bound()), axis=1)
    if not inside.any():
        return 0.0
    return float(_o3dreg.evaluate_registration(_cloud(moved[inside]), sim, thr, np.eye(4)).fitness)


def _global_guess(scene: np.ndarray, sim: o3d.geometry.PointCloud, sim_features: o3d.pipelines.registration.Feature,
                  g: float, voxel: float, *, with_scaling: bool, iterations: int,
                  max_points: int) -> tuple[float, np.ndarray, dict] | None:
    """(score, 4x4 sim -> scene similarity, diagnostics) from RANSAC on descriptors with the scene
    pre-scaled by ``g``, polished by coarse ICP; the score (fitness x precision on the whole clouds) also
    ranks scale guesses. None when RANSAC finds nothing or ICP leaves the guess's scale (by > 25%: a
    neighbouring guess covers that scale)."""
    cloud = _cap(_cloud(scene * g).voxel_down_sample(voxel), max_points)  # at about sim scale
    dist = 1.5 * voxel
    # Rigid hypotheses: the guess's scale is within ~12% of the truth, which three points tolerate, and
    # Open3D draws the three correspondences with replacement: one pair drawn thrice passes the checkers
    # and, with scaling, gives a scale-0 "similarity" that fits every point. ICP estimates the scale.
    ransac = _o3dreg.registration_ransac_based_on_feature_matching(
        sim, cloud, sim_features, _fpfh(cloud, voxel), True, dist,
        _o3dreg.TransformationEstimationPointToPoint(with_scaling=False), 3,
        [_o3dreg.CorrespondenceCheckerBasedOnEdgeLength(0.85), _o3dreg.CorrespondenceCheckerBasedOnDistance(dist)],
        _o3dreg.RANSACConvergenceCriteria(iterations, 0.999))
    if len(ransac.correspondence_set) < 3:
        return None
    m = ransac.transformation
    estimation = _o3dreg.TransformationEstimationPointToPoint(with_scaling=with_scaling)
    for thr in (3 * voxel, 1.5 * voxel):
        m = _o3dreg.registration_icp(sim, cloud, thr, m, estimation).transformation
    s = _matrix_scale(m)
    if not (np.all(np.isfinite(m)) and 0.8 < s < 1.25):
        return None
    fit = _o3dreg.evaluate_registration(sim, cloud, voxel, m).fitness
    prec = _precision(cloud, sim, m, voxel)
    info = {"scale_guess": float(g), "ransac_fitness": ransac.fitness,
            "ransac_inliers": len(ransac.correspondence_set), "coarse_fitness": fit, "coarse_precision": prec}
    return fit * prec, np.diag([1 / g, 1 / g, 1 / g, 1.0]) @ m, info


# ---------------------------------------------------------------------------------------------- register
def register(scene_points: np.ndarray, sim_points: np.ndarray, *, scale: float | None = None,
             scale_range: tuple[float, float] = (0.5, 2.0), with_scaling: bool = True, voxel: float | None = None,
             ransac_iterations: int = 100000, seed: int = 0, max_points: int = 40000,
             max_icp_points: int = 60000, threads: int | None = 1) -> Registration:
    """The similarity taking ``scene_points`` (N, 3; a splat's centres in its own frame) onto
    ``sim_points`` (M, 3; sim-frame surface samples of what the scene must contain, e.g. the robot at
    the scanned joint configuration, metres).

    ``scale``: a guess of the scene->sim scale, good to ~10% (None: try log-spaced guesses in
    ``scale_range``, 25% apart, and keep the one whose coarse alignment scores best on fitness x
    precision; with ``with_scaling=False`` the scale stays 1 and this is rigid). ``voxel`` (sim metres;
    default 1/40 of the sim cloud's bounding-box diagonal) sets the feature resolution: normals and
    descriptors use 2.5 and 5 voxels, RANSAC 1.5 voxels (at most ``ransac_iterations``), coarse ICP
    3 -> 1.5 voxels, the last steps 1 -> 0.3 voxels on clouds at voxel / 4 with the scene cropped to the
    sim cloud's box. Coarse clouds keep at most ``max_points`` and fine ones ``max_icp_points`` (random
    subsets): crop a large scene to the robot's surroundings rather than rely on that.
    Repeatable bit for bit given ``seed`` (Open3D's generator) with ``threads=1``, the default: Open3D's
    thread pool steals work, so with more threads (``None``: all cores, ~1.6x faster) the answer moves with
    the machine's load (by micrometres on a robot-sized scan). The process's Open3D thread limit is restored
    on return."""
    scene = np.asarray(scene_points, np.float64).reshape(-1, 3)
    sim = np.asarray(sim_points, np.float64).reshape(-1, 3)
    if len(scene) < 10 or len(sim) < 10:
        raise ValueError(f"need at least 10 points on each side, got {len(scene)} scene and {len(sim)} sim")
    if voxel is None:
        voxel = float(np.linalg.norm(sim.max(0) - sim.min(0))) / 40
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be >= 1 or None (all cores), got {threads}")
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(0 if threads is None else threads)
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # no "too few pairs" notes
            return _register(scene, sim, scale, scale_range, with_scaling, voxel, ransac_iterations, seed,
                             max_points, max_icp_points)
    finally:
        o3d.utility.set_max_threads(previous)


def _register(scene: np.ndarray, sim: np.ndarray, scale: float | None, scale_range: tuple[float, float],
              with_scaling: bool, voxel: float, ransac_iterations: int, seed: int, max_points: int,
              max_icp_points: int) -> Registration:
    o3d.utility.random.seed(seed)
    if not with_scaling:
        guesses = [1.0]
    elif scale is not None:
        guesses = [float(scale)]
    else:
        n = int(np.ceil(np.log(scale_range[1] / scale_range[0]) / np.log(1.25))) + 1
        guesses = [float(g) for g in np.geomspace(scale_range[0], scale_range[1], n)]
    sim_c = _cap(_cloud(sim), 50 * max_points).voxel_down_sample(voxel)
    sim_features = _fpfh(sim_c, voxel)
    tries = [_global_guess(scene, sim_c, sim_features, g, voxel, with_scaling=with_scaling,
                           iterations=ransac_iterations, max_points=max_points) for g in guesses]
    tries = [r for r in tries if r is not None]
    if not tries:
        raise RuntimeError("registration failed: no scale guess gave a consistent RANSAC hypothesis")
    _, m, info = max(tries, key=lambda r: r[0])

    # fine ICP: both clouds at voxel / 4, the scene cropped to the sim cloud's box (plus margin); the robot
    # is the source, so distances are in scene units (sim ones / s)
    s = 1.0 / _matrix_scale(m)
    sim_f = _cap(_cloud(sim).voxel_down_sample(voxel / 4), max_icp_points)
    moved = Registration.from_matrix(np.linalg.inv(m)).transform_points(scene)
    near = np.all((moved >= sim.min(0) - 2 * voxel) & (moved <= sim.max(0) + 2 * voxel), axis=1)
    scene_f = _cap(_cloud(scene[near]).voxel_down_sample(voxel / 4 / s), max_icp_points)
    estimation = _o3dreg.TransformationEstimationPointToPoint(with_scaling=with_scaling)
    criteria = _o3dreg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=50)
    for thr in (1.0, 0.5, 0.3):
        m = _o3dreg.registration_icp(sim_f, scene_f, thr * voxel / s, m, estimation, criteria).transformation
    s = 1.0 / _matrix_scale(m)
    scene_f.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel / s, max_nn=30))
    final = _o3dreg.registration_icp(sim_f, scene_f, 0.3 * voxel / s, m,
                                     _o3dreg.TransformationEstimationPointToPlane(), criteria)
    reg = Registration.from_matrix(np.linalg.inv(final.transformation), final.fitness, final.inlier_rmse * s,
                                   {**info, "voxel": voxel, "guesses": len(guesses)})
    return reg if with_scaling else replace(reg, scale=1.0)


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
