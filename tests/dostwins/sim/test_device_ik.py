"""DeviceIK (dostwins/sim/device_ik.py): every world's IK solved in Warp kernels (here on Warp's CPU device) gives
the joint positions of the host solve (BatchedIK, itself equal to each world's RobotIK.solve) for every shipped robot:
targets near, starts beyond the joint limits (limits binding: active sets), rows in any order of the worlds, worlds
left out untouched, the launches replayed from a captured graph."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import warp as wp

from dostwins import geometry
from dostwins.robots.batched_ik import BatchedIK
from dostwins.robots.ik import RobotIK
from dostwins.robots.registry import get_robot
from dostwins.sim.device_ik import DeviceIK
from dostwins.sim.replay import GraphReplay

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels

WORLDS = 6


def _problem(ik: RobotIK, rng: np.random.Generator, spread: float, reach: float, past: float | None = None):
    """Starts near home, targets near the tools there; ``past``: every world's second joint that far beyond its
    upper limit (the targets near the tool there: the limit binds on the way)."""
    home = np.concatenate([a.home for a in ik.robot.arms])
    q0 = home + rng.normal(0, spread, (WORLDS, len(home)))
    if past is not None:
        q0[:, 1] = ik.model.jnt_range[ik.model.joint(ik.robot.arms[0].joints[1]).id][1] + past
    tools = [ik.forward(q) for q in q0]
    pos = np.array([[p + rng.normal(0, reach, 3) for p, _q in t] for t in tools])
    quat = np.array([[geometry.quat_mul(geometry.rotvec_to_quat(rng.normal(0, 0.1, 3)), q) for _p, q in t]
                     for t in tools])
    return q0, pos, quat


@pytest.mark.parametrize("robot", ["panda", "ur5e", "aloha", "widowx"])
def test_device_ik_solves_as_the_host(robot):
    ik = RobotIK(get_robot(robot))
    host = BatchedIK([copy.deepcopy(ik) for _ in range(WORLDS)])
    dev = DeviceIK([copy.deepcopy(ik) for _ in range(WORLDS)], device="cpu")
    rng = np.random.default_rng(3)
    for spread, reach, past in ((0.05, 0.02, None), (0.3, 0.05, None), (0.05, 0.02, 0.03)):
        if past is not None:
            solved = host.qp_solved
        q0, pos, quat = _problem(ik, rng, spread, reach, past)  # near; wide starts; a start beyond a limit
        order = rng.permutation(WORLDS)[:WORLDS - 1]  # rows in another order, one world left out
        got = dev.solve(q0[order], pos[order], quat[order], worlds=order)
        want = host.solve(q0[order], pos[order], quat[order], worlds=order)
        # float32 kernels against float64: measured within 8e-6 rad
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4, err_msg=f"{robot} ({spread}, {reach})")
        for row in range(len(order)):  # the tools end as near their targets as the host's
            for (p, _q), (p2, _q2), t in zip(ik.forward(got[row]), ik.forward(want[row]), pos[order][row],
                                             strict=True):
                assert np.linalg.norm(p - t) <= np.linalg.norm(p2 - t) + 1e-4
    assert host.qp_solved > solved, "no limit bound in the starts beyond the limits"
    assert int(dev.unsettled.numpy()[0]) == 0


def test_device_ik_out_of_reach_ends_like_the_host():
    """Targets half a metre off (48 rows): neither solve converges and the host's own result moves by up to ~0.1 rad
    for a 1e-6 rad change of the start (its path through the limits is that sensitive), so the device is held to
    the host in aggregate: most rows within 0.02 rad of the host's (measured 83%), the tools' mean distance to their
    targets within 10% of the host's, every joint within its limits."""
    ik = RobotIK(get_robot("panda"))
    dev = DeviceIK([copy.deepcopy(ik) for _ in range(WORLDS)], device="cpu")
    ends, agree = [], []
    for seed in range(3, 11):
        host = BatchedIK([copy.deepcopy(ik) for _ in range(WORLDS)])
        q0, pos, quat = _problem(ik, np.random.default_rng(seed), 0.05, 0.5)
        got, want = dev.solve(q0, pos, quat), host.solve(q0, pos, quat)
        lo, hi = host.lower[~host.apart], host.upper[~host.apart]
        assert (got >= lo - 1e-4).all() and (got <= hi + 1e-4).all()
        agree += list(np.abs(got - want).max(1) < 0.02)
        ends += [[np.linalg.norm(ik.forward(q[r])[0][0] - pos[r, 0]) for q in (got, want)] for r in range(WORLDS)]
    dev_end, host_end = np.mean(ends, axis=0)
    assert np.mean(agree) >= 0.7 and abs(dev_end - host_end) <= 0.1 * host_end, (np.mean(agree), dev_end, host_end)


def test_device_ik_launches_replay_from_a_graph():
    ik = RobotIK(get_robot("panda"))
    dev = DeviceIK([copy.deepcopy(ik) for _ in range(WORLDS)], device="cpu")
    q0, pos, quat = _problem(ik, np.random.default_rng(5), 0.05, 0.02)
    want = dev.solve(q0, pos, quat)
    replay = GraphReplay("cpu")
    with wp.ScopedDevice("cpu"):
        q_in, out = wp.array(q0.astype(np.float32), dtype=float), wp.zeros(q0.shape, dtype=float)
        p, q = wp.array(pos.astype(np.float32), dtype=wp.vec3), wp.array(quat.astype(np.float32), dtype=wp.quat)
        skip = wp.array(np.r_[np.zeros(WORLDS - 1), 1].astype(np.int32), dtype=int)
        for _ in range(3):  # run, capture, replay
            out.zero_()
            replay.run("ik", lambda: dev.launch(q_in, p, q, skip, out))
            got = out.numpy()
            np.testing.assert_allclose(got[:-1], want[:-1], rtol=0, atol=1e-6)
            np.testing.assert_array_equal(got[-1], q0[-1].astype(np.float32))  # the skipped world keeps its start
    assert replay.graphs


def test_device_ik_refuses_bad_settings():
    ik = RobotIK(get_robot("panda"))
    with pytest.raises(ValueError, match=r"DeviceIK.solve: worlds \[1, 1\] name a world twice"):
        DeviceIK([ik, ik], device="cpu").solve(np.zeros((2, 7)), np.zeros((2, 1, 3)), np.zeros((2, 1, 4)), [1, 1])
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        DeviceIK([ik], device="cpu", iterations=0)
    other = copy.deepcopy(ik)
    other.model.jnt_range[0] = (-0.1, 0.1)
    with pytest.raises(ValueError, match="differ in home or joint limits"):
        DeviceIK([ik, other], device="cpu")


@pytest.mark.parametrize("task", ["pick_cube", pytest.param("aloha_handover", marks=pytest.mark.slow)])
def test_a_batch_solves_its_ik_on_the_device_as_on_the_host(task):
    """TwinBatch(ik_on_device=True) (the default on a GPU): the ee_abs expert's first 30 steps of two worlds track the
    host-IK batch's (float32 against float64 solves: within 2e-4 rad)."""
    from dostwins.sim import TwinBatch

    from .parity import batch_episodes

    kw = dict(backend="mjwarp", device="cpu", render=False, controller="ee_abs")
    dev, host = TwinBatch(task, 2, ik_on_device=True, **kw), TwinBatch(task, 2, **kw)
    try:
        assert isinstance(dev.ik, DeviceIK) and isinstance(host.ik, BatchedIK)
        got, ref = batch_episodes(dev, [3, 4], steps=30), batch_episodes(host, [3, 4], steps=30)
        for g, r in zip(got, ref, strict=True):
            assert len(g.arm) == len(r.arm) == 30
            gap = np.abs(g.arm - r.arm).max()
            assert 0 < gap < 2e-4, gap  # (0: the device's solve is its own)
    finally:
        dev.close()
        host.close()
    with pytest.raises(ValueError, match="TwinBatch.ik_on_device solves on the mjwarp backend's device"):
        TwinBatch("pick_cube", 2, backend="mujoco", render=False, controller="ee_abs", ik_on_device=True)
