"""The experts of a batch as one computation (dostwins.tasks.batched_expert): the actions of each world's lone
expert over whole episodes on MuJoCo C worlds, worlds in different phases and starting episodes at different steps;
a world whose plan raises fails alone; the batched rotations are MuJoCo's and dostwins.geometry's."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from dostwins import geometry
from dostwins.sim import TwinBatch
from dostwins.tasks import batched_expert as be
from dostwins.tasks.batched_expert import ExpertBatch
from dostwins.tasks.expert import Expert

ATOL = 1e-6  # float32 actions; measured: equal to the bit on every task and controller but for a few 1e-17s


def lockstep(task: str, controller: str, seeds: list[int], late: dict[int, int] | None = None) -> int:
    """World i runs ``seeds[i]``'s episode; each step the batch's experts act and so does a lone expert per world from
    the same state (the batch is stepped by the batch's actions). ``late``: world -> the step it starts its episode
    at (reset then, as a world of a collection taking the next episode). Asserts every action equal; returns the
    steps run."""
    late = late or {}
    batch = TwinBatch(task, len(seeds), backend="mujoco", render=False, controller=controller)
    try:
        experts = ExpertBatch(batch.worlds)
        lone: dict[int, Expert] = {}
        live: set[int] = set()
        horizon = batch.worlds[0].task.horizon
        steps = 0
        for t in range(horizon + max(late.values(), default=0)):
            starting = [i for i in range(len(seeds)) if late.get(i, 0) == t]
            if starting:
                batch.reset({i: seeds[i] for i in starting})
                for i in starting:
                    experts.begin(i)
                    lone[i] = batch.worlds[i].expert()
                    live.add(i)
            if not live:
                break
            actions, failed = experts.act(sorted(live))
            assert not failed and actions.keys() == live
            for i in sorted(live):
                want = lone[i].act(batch.worlds[i])
                assert actions[i].dtype == np.float32 and actions[i].shape == want.shape
                np.testing.assert_allclose(actions[i], want, rtol=0, atol=ATOL,
                                           err_msg=f"{task} {controller} world {i} (seed {seeds[i]}) at step {t}")
            for i, (_o, _r, term, trunc, _info) in batch.step(actions).items():
                if term or trunc or batch.worlds[i].steps >= horizon:
                    live.discard(i)
            steps += 1
        return steps
    finally:
        batch.close()


@pytest.mark.parametrize("task,controller", [
    ("pick_cube", "ee_abs"), ("stack_cube", "ee_abs"), ("push_buttons", "ee_delta"), ("aloha_handover", "ee_abs"),
    ("aloha_handover", "ee_delta"), ("set_plates", "ee_abs"), ("fruits_in_basket", "ee_abs"), ("pick_cube", "joint"),
    ("stack_cube", "joint"), ("aloha_handover", "joint"), ("push_buttons", "joint")])
def test_batched_experts_act_as_lone_ones_over_whole_episodes(task, controller):
    """Two worlds of different seeds, the second starting 7 steps late: different segments at every step."""
    assert lockstep(task, controller, [3, 8], late={1: 7}) > 7


def test_a_world_whose_plan_raises_fails_alone():
    batch = TwinBatch("pick_cube", 3, backend="mujoco", render=False)
    try:
        batch.reset({0: 0, 1: 1, 2: 2})
        experts = ExpertBatch(batch.worlds)
        for i in range(3):
            experts.begin(i)
        broken = experts.experts[1]
        broken.segments[0].targets = lambda env: 1 / 0  # its task's code raises when the segment starts
        actions, failed = experts.act([0, 1, 2])
        assert actions.keys() == {0, 2} and list(failed) == [1] and isinstance(failed[1], ZeroDivisionError)
        lone = batch.worlds[2].expert()
        np.testing.assert_array_equal(actions[2], lone.act(batch.worlds[2]))
        actions, failed = experts.act([0, 2])  # the world left out: the others go on
        assert actions.keys() == {0, 2} and not failed
    finally:
        batch.close()


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_batched_rotations_are_the_scalar_ones():
    rng = np.random.default_rng(0)
    q, r = _random_quats(rng, 400), _random_quats(rng, 400)
    np.testing.assert_allclose(be.quat_mul(q, r), [geometry.quat_mul(a, b) for a, b in zip(q, r)], atol=1e-15)
    np.testing.assert_allclose(be.quat_to_mat(q), [geometry.quat_to_mat(a).reshape(9) for a in q], atol=1e-15)
    mats = np.array([geometry.quat_to_mat(a).reshape(9) for a in q])
    got = be.mat_to_quat(mats)
    want = np.array([geometry.mat_to_quat(m) for m in mats])
    branches = {int(np.argmax([1 + m[0] + m[4] + m[8], 1 + m[0] - m[4] - m[8], 1 - m[0] + m[4] - m[8],
                               1 - m[0] - m[4] + m[8]])) for m in mats}
    assert branches == {0, 1, 2, 3}  # every case of mju_mat2Quat
    np.testing.assert_allclose(got, want, atol=1e-14)
    upright = mats[mats[:, 0] + mats[:, 4] + mats[:, 8] > 0]  # the all-upright fast path
    np.testing.assert_allclose(be.mat_to_quat(upright), [geometry.mat_to_quat(m) for m in upright], atol=1e-14)
    locked = geometry.euler_to_quat([0.3, math.pi / 2, -0.4])  # gimbal lock: all in yaw
    for a in [*q, locked]:
        np.testing.assert_allclose(be.quat_to_euler(a[None])[0], geometry.quat_to_euler(a), atol=1e-12)
    near = np.array([1.0, 1e-17, 0, 0])  # no axis; and a turn past pi (w < 0)
    for a in [*q, near, -near]:
        np.testing.assert_allclose(be.quat_to_rotvec(a[None])[0], geometry.quat_to_rotvec(a), atol=1e-14)
    v = rng.normal(size=(200, 3)) * rng.uniform(0, 3, (200, 1))
    v[0] = 0.0
    np.testing.assert_allclose(be.rotvec_to_quat(v), [geometry.rotvec_to_quat(x) for x in v], atol=1e-15)
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, q[0])
    np.testing.assert_allclose(be.quat_to_mat(q[:1])[0], m, atol=1e-16)


def test_paths_the_long_way_round_and_nearly_still_are_the_lone_experts():
    """Segments whose goal quaternion has the other sign (the slerp takes the shorter way), turns too small for a
    slerp (linear), large turns, and a hold: the batch's eased poses are the lone expert's."""
    batch = TwinBatch("pick_cube", 2, backend="mujoco", render=False, controller="ee_abs")
    try:
        batch.reset({0: 0, 1: 1})
        experts = ExpertBatch(batch.worlds)
        lone = []
        for i, w in enumerate(batch.worlds):
            experts.begin(i)
            p, q = w.scene.binding.ee_pose(w.data, 0)
            turned = geometry.quat_mul(geometry.axis_angle_quat([0, 0, 1], 0.8 + i), q)
            for ex in (experts.experts[i], plan := Expert(w)):
                ex.segments.clear()
                ex.move([(p + [0.05, 0, 0], -turned)], grips=[0.5], hold=2)  # the other sign of a turned pose
                ex.move([(p, -geometry.quat_mul(geometry.axis_angle_quat([1, 0, 0], 1e-3), q))], grips=[0.0])
                ex.move([None], grips=[1.0], min_steps=3)
            lone.append(plan)
        for t in range(40):
            actions, failed = experts.act([0, 1])
            assert not failed
            for i in (0, 1):
                np.testing.assert_allclose(actions[i], lone[i].act(batch.worlds[i]), rtol=0, atol=ATOL,
                                           err_msg=f"world {i} step {t}")
            batch.step(actions)
    finally:
        batch.close()
