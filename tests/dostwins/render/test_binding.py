"""SplatBinding: splats bound to MuJoCo bodies follow them through a rollout; world capture round trip."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dostwins.geometry import quat_to_mat
from dostwins.render.binding import BindingError, SplatBinding
from dostwins.render.sh import sh_colors
from dostwins.render.splats import Splats, quat_matrices

BOX = mujoco.mjtGeom.mjGEOM_BOX


def make_model() -> mujoco.MjModel:
    """A floor and a static post (world body), a hinged arm swinging about y, and a free-falling box."""
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
    spec.worldbody.add_geom(name="post", type=BOX, size=[0.05, 0.05, 0.3], pos=[-0.5, 0, 0.3])
    arm = spec.worldbody.add_body(name="arm", pos=[0, 0, 1])
    arm.add_joint(name="hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
    arm.add_geom(name="arm_geom", type=BOX, size=[0.2, 0.02, 0.03], pos=[0.2, 0, 0], quat=[0.98, 0, 0, 0.2])
    cube = spec.worldbody.add_body(name="cube", pos=[0.5, 0.4, 0.8])
    cube.add_freejoint()
    cube.add_geom(name="cube_geom", type=BOX, size=[0.05, 0.04, 0.03], pos=[0.01, 0, 0])
    return spec.compile()


def box_surface(rng: np.random.Generator, half: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) points on the surface of a box with half sizes ``half``, in the box's frame."""
    p = rng.uniform(-1.0, 1.0, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = rng.choice([-1.0, 1.0], n) * half[axis]
    return p


def random_splats(rng: np.random.Generator, means: np.ndarray, degree: int = 3) -> Splats:
    n = len(means)
    return Splats(means, rng.normal(size=(n, 4)), rng.uniform(0.001, 0.01, (n, 3)), rng.uniform(0.1, 1.0, n),
                  0.3 * rng.normal(size=(n, (degree + 1) ** 2, 3)))


def geom_splats_in_body(rng: np.random.Generator, model: mujoco.MjModel, geom: str, n: int) -> Splats:
    """Splats on a box geom's surface, in its body's frame (from the model's geom_pos / geom_quat)."""
    g = model.geom(geom)
    pts = box_surface(rng, model.geom_size[g.id], n) @ quat_to_mat(model.geom_quat[g.id]).T + model.geom_pos[g.id]
    return random_splats(rng, pts)


def geom_frame_coords(model: mujoco.MjModel, data: mujoco.MjData, geom: str, world: np.ndarray) -> np.ndarray:
    """World points in a geom's frame, normalised by its half sizes (a point on the box surface has max |c| = 1)."""
    g = model.geom(geom).id
    local = (world - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
    return local / model.geom_size[g]


def assert_on_surface(model, data, geom, world):
    c = np.abs(geom_frame_coords(model, data, geom, world.astype(np.float64)))
    np.testing.assert_allclose(c.max(axis=1), 1.0, atol=2e-4)


@pytest.fixture
def rollout():
    model = make_model()
    data = mujoco.MjData(model)
    data.qvel[:] = [3.0, 0.5, 0.0, 1.0, 4.0, -3.0, 2.0]  # hinge swing; box thrown sideways and spun
    mujoco.mj_forward(model, data)
    return model, data


def test_binding_follows_bodies_through_a_rollout(rollout):
    model, data = rollout
    rng = np.random.default_rng(0)
    post = geom_splats_in_body(rng, model, "post", 300)  # world body frame == world frame
    arm = geom_splats_in_body(rng, model, "arm_geom", 400)
    cube = geom_splats_in_body(rng, model, "cube_geom", 500)
    binding = SplatBinding.from_groups(model, [("world", post), ("arm", arm), (model.body("cube").id, cube)])
    assert len(binding) == 1200 and binding.nbody == 3
    assert binding.group_sizes() == {"world": 300, "arm": 400, "cube": 500}
    np.testing.assert_array_equal(binding.body_ids, np.repeat([0, 1, 2], [300, 400, 500]))

    start_cube = data.xpos[2].copy()
    dirs = rng.normal(size=(1200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for _ in range(3):
        for _ in range(100):
            mujoco.mj_step(model, data)
        posed = binding.posed(data.xpos, data.xquat)
        assert isinstance(posed, Splats) and len(posed) == 1200
        np.testing.assert_array_equal(posed.means[:300], post.means)  # the world body stays put
        np.testing.assert_allclose(posed.sh[:300], post.sh, atol=1e-7)
        assert_on_surface(model, data, "post", posed.means[:300])
        for body, sl, local in (("arm", slice(300, 700), arm), ("cube", slice(700, 1200), cube)):
            b = model.body(body).id
            Rb = quat_to_mat(data.xquat[b])
            np.testing.assert_allclose(posed.means[sl], data.xpos[b] + local.means @ Rb.T, atol=1e-5)
            np.testing.assert_allclose(quat_matrices(posed.quats[sl]), Rb @ quat_matrices(local.quats), atol=1e-5)
            np.testing.assert_allclose(posed.scales[sl], local.scales)
            # the colour seen along R d after the motion equals the body-frame colour along d
            np.testing.assert_allclose(sh_colors(posed.sh[sl], dirs[sl] @ Rb.T), sh_colors(local.sh, dirs[sl]),
                                       atol=1e-5)
        assert_on_surface(model, data, "arm_geom", posed.means[300:700])
        assert_on_surface(model, data, "cube_geom", posed.means[700:])
    assert np.linalg.norm(data.xpos[2] - start_cube) > 0.3  # the box really moved
    assert abs(data.xquat[1][0]) < 0.95 and abs(data.xquat[2][0]) < 0.95  # and both bodies turned


def test_posed_batch_matches_posing_each_world(rollout):
    model, data = rollout
    rng = np.random.default_rng(1)
    binding = SplatBinding.from_groups(model, [("arm", geom_splats_in_body(rng, model, "arm_geom", 50)),
                                               ("world", geom_splats_in_body(rng, model, "post", 20)),
                                               ("cube", geom_splats_in_body(rng, model, "cube_geom", 30))])
    xpos, xquat = [], []
    for _ in range(4):
        for _ in range(60):
            mujoco.mj_step(model, data)
        xpos.append(data.xpos.copy())
        xquat.append(data.xquat.copy())
    batch = binding.posed_batch(np.stack(xpos), np.stack(xquat))
    assert batch.means.shape == (4, 100, 3) and batch.quats.shape == (4, 100, 4)
    assert batch.sh.shape == (4, 100, 16, 3) and batch.scales.shape == (4, 100, 3)
    assert batch.opacities.shape == (4, 100)
    np.testing.assert_array_equal(batch.body_ids, binding.body_ids)
    for w in range(4):
        one = binding.posed(xpos[w], xquat[w])
        for name in ("means", "quats", "scales", "opacities", "sh"):
            np.testing.assert_allclose(getattr(batch, name)[w], getattr(one, name), atol=1e-6, err_msg=name)
    assert np.abs(batch.means[0] - batch.means[3]).max() > 0.1  # the worlds differ


def test_from_world_round_trip_and_follow(rollout):
    model, data = rollout
    rng = np.random.default_rng(2)
    data.qpos[0] = 0.7  # capture at a non-trivial configuration
    data.qpos[1:4] = [0.3, -0.2, 0.6]
    q = rng.normal(size=4)
    data.qpos[4:8] = q / np.linalg.norm(q)
    mujoco.mj_forward(model, data)
    points, labels = [], []
    for geom, n in (("post", 200), ("arm_geom", 200), ("cube_geom", 300)):
        g = model.geom(geom).id
        local = box_surface(rng, model.geom_size[g], n)
        points.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
        labels.append(np.full(n, model.geom_bodyid[g]))
    order = rng.permutation(700)  # interleave the groups
    world = random_splats(rng, np.concatenate(points)[order])
    labels = np.concatenate(labels)[order]

    binding = SplatBinding.from_world(model, data, world, labels)
    np.testing.assert_array_equal(binding.body_ids, labels)
    back = binding.posed(data.xpos, data.xquat)
    np.testing.assert_allclose(back.means, world.means, atol=1e-5)
    np.testing.assert_allclose(np.abs(np.sum(back.quats * world.quats, axis=1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(back.sh, world.sh, atol=1e-5)
    np.testing.assert_array_equal(back.scales, world.scales)
    np.testing.assert_array_equal(back.opacities, world.opacities)

    # the stored local coordinates are the body frame: the box's splats sit on its surface via geom_pos/quat
    cube = labels == model.body("cube").id
    g = model.geom("cube_geom").id
    in_geom = (binding.local.means[cube] - model.geom_pos[g]) @ quat_to_mat(model.geom_quat[g])
    np.testing.assert_allclose(np.abs(in_geom / model.geom_size[g]).max(axis=1), 1.0, atol=2e-4)
    assert np.abs(binding.local.means[cube] - world.means[cube]).max() > 0.1  # and differ from world coordinates

    # after capture, the splats follow the bodies
    for _ in range(150):
        mujoco.mj_step(model, data)
    moved = binding.posed(data.xpos, data.xquat)
    for geom in ("post", "arm_geom", "cube_geom"):
        sel = labels == model.geom_bodyid[model.geom(geom).id]
        assert_on_surface(model, data, geom, moved.means[sel])
    assert np.abs(moved.means[cube] - world.means[cube]).max() > 0.1


def test_mixed_degrees_are_padded_and_degree_zero_needs_no_rotation(rollout):
    model, data = rollout
    rng = np.random.default_rng(3)
    a = random_splats(rng, rng.normal(size=(10, 3)), degree=0)
    b = random_splats(rng, rng.normal(size=(5, 3)), degree=2)
    binding = SplatBinding.from_groups(model, [("cube", a), ("arm", b)])
    assert binding.local.sh_degree == 2
    for _ in range(50):
        mujoco.mj_step(model, data)
    posed = binding.posed(data.xpos, data.xquat)
    np.testing.assert_allclose(posed.sh[:10], binding.local.sh[:10], atol=1e-7)  # only DC: colour is isotropic
    flat = SplatBinding.from_groups(model, [("cube", a)])
    np.testing.assert_array_equal(flat.posed(data.xpos, data.xquat).sh, a.sh)


def test_errors_are_clear(rollout):
    model, data = rollout
    rng = np.random.default_rng(4)
    s = random_splats(rng, rng.normal(size=(6, 3)))
    with pytest.raises(BindingError, match="unknown body 'gripper'.*world, arm, cube"):
        SplatBinding.from_groups(model, [("gripper", s)])
    with pytest.raises(BindingError, match="body id 3 is out of range"):
        SplatBinding.from_groups(model, [(3, s)])
    with pytest.raises(BindingError, match="at least one"):
        SplatBinding.from_groups(model, [])
    with pytest.raises(BindingError, match=r"shape \(6,\); got shape \(5,\)"):
        SplatBinding.from_world(model, data, s, np.zeros(5, int))
    with pytest.raises(BindingError, match=r"does not have: \[-1, 7\]"):
        SplatBinding.from_world(model, data, s, np.array([0, 1, 2, 7, -1, 7]))
    with pytest.raises(BindingError, match="integer"):
        SplatBinding.from_world(model, data, s, np.zeros(6))
    binding = SplatBinding.from_groups(model, [("arm", s)])
    with pytest.raises(BindingError, match=r"xpos must be \(W, 3, 3\)"):
        binding.posed_batch(np.zeros((2, 4, 3)), np.zeros((2, 4, 4)))
    with pytest.raises(BindingError, match="xquat must be"):
        binding.posed(data.xpos, data.xquat[:, :3])
    with pytest.raises(BindingError, match="posed_batch"):
        binding.posed(data.xpos[None], data.xquat[None])
    # BindingError is a ValueError, like every splat error
    assert issubclass(BindingError, ValueError)
