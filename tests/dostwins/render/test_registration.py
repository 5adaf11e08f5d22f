"""Real2Sim registration and segmentation on splats made from the sim (mesh -> splat of the Panda), moved by
a known random similarity, with noise on the centres and clutter (a table plane, blobs, floaters) added."""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from dostwins.render.binding import SplatBinding
from dostwins.render.meshsplat import sample_surfaces, splats_from_model
from dostwins.geometry import rotation_angle
from dostwins.render.registration import Registration, majority_vote, register, segment
from dostwins.render.sh import sh_colors
from dostwins.render.splats import Splats
from tests.dostwins.helpers import bare_scene

Q_SCAN = [0.3, -0.4, 0.2, -2.0, 0.1, 1.9, 0.5]  # the joint configuration "at capture"


@dataclass
class Case:
    model: mujoco.MjModel
    data: mujoco.MjData
    world: Splats          # sim frame: robot splats, then clutter, noisy centres
    labels: np.ndarray     # (N,) true body ids (0 = clutter)
    n_robot: int
    sim_points: np.ndarray  # robot surface samples in the sim frame (an independent draw)


@pytest.fixture(scope="module")
def panda():
    scene = bare_scene("panda")
    d = mujoco.MjData(scene.model)
    scene.binding.set_home(d, q=Q_SCAN, gripper=0.5)
    mujoco.mj_forward(scene.model, d)
    return scene.model, d


def _clutter(rng: np.random.Generator) -> np.ndarray:
    """Centres of background gaussians around a Panda on a table at z = 0.75: the table top (1 cm grid
    jittered), 20 blobs (ellipsoidal shells 2-8 cm) on it, 3000 floaters in the air."""
    n = 12000
    table = np.c_[rng.uniform(-0.8, 0.4, n), rng.uniform(-0.5, 0.5, n), np.full(n, 0.75)]
    blobs = []
    for _ in range(20):
        c = np.r_[rng.uniform(-0.3, 0.35), rng.uniform(-0.45, 0.45), 0.75 + rng.uniform(0.02, 0.1)]
        r = rng.uniform(0.02, 0.08)
        u = rng.normal(size=(int(4 * np.pi * r * r / 0.005 ** 2), 3))
        blobs.append(c + r * u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(0.6, 1.4, 3))
    floaters = rng.uniform([-0.8, -0.5, 0.75], [0.4, 0.5, 1.6], (3000, 3))
    return np.concatenate([table, *blobs, floaters])


def _case(model, data, seed: int) -> Case:
    rng = np.random.default_rng(seed)
    robot_bodies = range(1, model.nbody)
    binding = SplatBinding.from_groups(model, splats_from_model(model, 0.005, bodies=robot_bodies, seed=seed))
    robot = binding.posed(data.xpos, data.xquat)
    bg = _clutter(rng)
    n_bg = len(bg)
    clutter = Splats.from_rgb(bg, Rotation.random(n_bg, random_state=seed).as_quat(scalar_first=True),
                              rng.uniform(0.002, 0.006, (n_bg, 3)), np.full(n_bg, 0.8), rng.uniform(0, 1, (n_bg, 3)))
    world = Splats.concat([robot, clutter])
    world.means = world.means + rng.normal(0, 0.001, world.means.shape).astype(np.float32)  # 1 mm noise
    labels = np.r_[binding.body_ids, np.zeros(n_bg, int)]
    sim = sample_surfaces(model, 0.005, bodies=robot_bodies, seed=seed + 1000).in_world(data)[0]
    return Case(model, data, world, labels, len(robot), sim)


def _random_similarity(rng: np.random.Generator, scaled: bool) -> Registration:
    """A random scene->sim similarity (scale in [0.5, 2] when ``scaled``)."""
    s = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0)))) if scaled else 1.0
    return Registration(s, Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                        rng.uniform(-2, 2, 3))


def _errors(reg: Registration, true: Registration, scene_robot: np.ndarray) -> tuple[float, float, float]:
    """(max point error on the robot (m), error at the robot's centroid (m), rotation error (deg))."""
    err = np.linalg.norm(reg.transform_points(scene_robot) - true.transform_points(scene_robot), axis=1)
    c = scene_robot.mean(0, keepdims=True)
    centre = float(np.linalg.norm(reg.transform_points(c) - true.transform_points(c)))
    return float(err.max()), centre, float(np.degrees(rotation_angle(reg.R @ true.R.T)))


def _run(case: Case, true: Registration, **kw) -> dict:
    scene = true.inverse().apply(case.world)  # the splat as reconstructed: its own frame and scale
    t0 = time.perf_counter()
    reg = register(scene.means, case.sim_points, **kw)
    t_reg = time.perf_counter() - t0
    max_err, centre, rot = _errors(reg, true, scene.means[:case.n_robot].astype(np.float64))
    t0 = time.perf_counter()
    labels = segment(reg.apply(scene), case.model, case.data, margin=0.01, k=10)
    t_seg = time.perf_counter() - t0
    truth = case.labels
    return {"reg": reg, "max_err": max_err, "centre_err": centre, "rot_deg": rot,
            "scale_err": reg.scale / true.scale - 1, "robot_vs_bg": float(np.mean((labels > 0) == (truth > 0))),
            "exact": float(np.mean(labels == truth)),
            "t_register": t_reg, "t_segment": t_seg}


def _check(r: dict) -> None:
    assert r["max_err"] < 0.005 and r["rot_deg"] < 0.5, r
    assert r["robot_vs_bg"] >= 0.95, r
    assert r["exact"] >= 0.9, r  # link ids too (links' meshes meet at the joints: a few % are ambiguous)


# ---------------------------------------------------------------------------------------------- building blocks
def test_registration_matrix_round_trip():
    """Open3D's 4x4 results are read back into (scale, R, t); a matrix that is no similarity is refused."""
    reg = Registration(0.37, Rotation.random(random_state=0).as_matrix(), np.array([1.0, -2.0, 0.5]))
    back = Registration.from_matrix(reg.matrix, fitness=0.9, rmse=0.01, info={"a": 1})
    assert np.isclose(back.scale, reg.scale) and np.allclose(back.R, reg.R) and np.allclose(back.t, reg.t)
    assert (back.fitness, back.rmse, back.info) == (0.9, 0.01, {"a": 1})
    inv = Registration.from_matrix(np.linalg.inv(reg.matrix))
    p = np.random.default_rng(1).normal(size=(10, 3))
    assert np.allclose(inv.transform_points(reg.transform_points(p)), p)
    assert np.allclose(reg.inverse().matrix, inv.matrix)
    with pytest.raises(ValueError, match="not a similarity"):
        Registration.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_registration_apply_moves_means_covariances_and_sh():
    rng = np.random.default_rng(2)
    n = 50
    sh = rng.normal(0, 0.3, (n, 4, 3)).astype(np.float32)  # degree 1
    spl = Splats(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), rng.uniform(0.01, 0.1, (n, 3)),
                 rng.uniform(0.1, 1, n), sh)
    reg = Registration(1.7, Rotation.random(random_state=3).as_matrix(), np.array([0.3, -1.0, 2.0]))
    out = reg.apply(spl)
    assert np.allclose(out.means, reg.transform_points(spl.means), atol=1e-5)
    cov = reg.scale ** 2 * np.einsum("ij,njk,lk->nil", reg.R, spl.covariances(), reg.R)
    assert np.allclose(out.covariances(), cov, rtol=1e-4, atol=1e-9)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(sh_colors(out.sh, d @ reg.R.T), sh_colors(spl.sh, d), atol=1e-5)
    assert np.allclose(out.opacities, spl.opacities)
    back = reg.inverse().apply(out)
    assert np.allclose(back.means, spl.means, atol=1e-5) and np.allclose(back.covariances(), spl.covariances(),
                                                                           rtol=1e-3, atol=1e-9)


def test_majority_vote_cleans_isolated_labels_only():
    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(*[np.arange(20) * 0.01] * 2, indexing="ij"), -1).reshape(-1, 2)
    pts = np.c_[g, np.zeros(len(g))]
    truth = np.where(pts[:, 0] < 0.1, 3, 5)
    noisy = truth.copy()
    flip = rng.choice(len(pts), 20, replace=False)
    noisy[flip] = 7
    lonely = np.array([[1.0, 1.0, 1.0]])
    out = majority_vote(np.r_[pts, lonely], np.r_[noisy, 9], k=9, radius=0.03)
    assert np.mean(out[:-1] == truth) > 0.99 and out[-1] == 9  # a point with no neighbours keeps its label


def test_segment_labels_posed_bodies_and_background(panda):
    m, d = panda
    s = sample_surfaces(m, 0.01, bodies=range(1, m.nbody), seed=7)
    pts, nrm = s.in_world(d)
    # 0.5 mm of noise: still that link. (Where a link's surface runs just inside the next link's shell at
    # a joint, points pushed outward go to the other link; a scan would not see those surfaces.)
    off = pts + np.random.default_rng(8).normal(0, 0.0005, pts.shape)
    far = pts + nrm * 0.05  # 5 cm outside: background unless another link is near
    labels = segment(off, m, d, margin=0.01)
    assert np.mean(labels == s.body) > 0.95 and np.mean(labels > 0) > 0.99
    assert np.mean(segment(far, m, d, margin=0.01) == 0) > 0.8


# ---------------------------------------------------------------------------------------------- the test
def test_recovers_a_random_similarity_and_the_labels(panda):
    """Unknown scale (searched in [0.5, 2]): transform within 5 mm / 0.5 deg, >= 95% labels right."""
    case = _case(*panda, seed=0)
    r = _run(case, _random_similarity(np.random.default_rng(10), scaled=True))
    _check(r)  # (its time is bench material, not a test's: it ran 20.4 s once on a loaded box)


def test_recovers_a_rigid_transform(panda):
    case = _case(*panda, seed=1)
    true = _random_similarity(np.random.default_rng(11), scaled=False)
    r = _run(case, true, with_scaling=False)
    _check(r)
    assert r["reg"].scale == 1.0
    # seeded and on one Open3D thread (the default): the same answer again, bit for bit, however loaded the
    # machine (with Open3D's work-stealing threads it moved by micrometres under a loaded CI run)
    again = register(true.inverse().apply(case.world).means, case.sim_points, with_scaling=False)
    np.testing.assert_array_equal(again.matrix, r["reg"].matrix)


def test_thread_limit_is_checked_and_restored(panda):
    with pytest.raises(ValueError, match="threads must be >= 1"):
        register(np.zeros((20, 3)), np.ones((20, 3)), threads=0)
    before = o3d.utility.get_max_threads()
    case = _case(*panda, seed=1)
    register(case.sim_points[::4] + 0.01, case.sim_points, with_scaling=False, ransac_iterations=2000, threads=1)
    assert o3d.utility.get_max_threads() == before


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["rigid", "hint", "search"])
def test_many_random_transforms(panda, mode):
    """Six random transforms per mode (rigid; a scale hint off by up to 10%; scale unknown)."""
    rng = np.random.default_rng({"rigid": 20, "hint": 21, "search": 22}[mode])
    for trial in range(6):
        case = _case(*panda, seed=100 + trial)
        true = _random_similarity(rng, scaled=mode != "rigid")
        kw = {"rigid": {"with_scaling": False}, "hint": {"scale": true.scale * rng.uniform(0.9, 1.1)},
              "search": {}}[mode]
        _check(_run(case, true, seed=trial, **kw))
