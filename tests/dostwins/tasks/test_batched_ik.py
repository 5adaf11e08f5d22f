"""BatchedIK (dostwins/robots/batched_ik.py, the batched experts' joint actions): every world's RobotIK.solve at once,
equal to the lone solves for every shipped robot - targets near and out of reach, starts inside and beyond the joint
limits (a binding limit: mink's QP for that world), fingers at their limits."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dostwins import geometry
from dostwins.robots.batched_ik import BatchedIK
from dostwins.robots.ik import RobotIK
from dostwins.robots.registry import get_robot


@pytest.mark.parametrize("robot", ["panda", "ur5e", "aloha", "widowx"])
def test_batched_ik_solves_as_each_world_alone(robot):
    ik = RobotIK(get_robot(robot))
    worlds = 6
    batch, lone = BatchedIK([copy.deepcopy(ik) for _ in range(worlds)]), [copy.deepcopy(ik) for _ in range(worlds)]
    rng = np.random.default_rng(3)
    home = np.concatenate([a.home for a in ik.robot.arms])
    for spread, reach in ((0.05, 0.02), (0.3, 0.05), (0.05, 0.5)):  # near; beyond limits; out of reach
        q0 = home + rng.normal(0, spread, (worlds, len(home)))
        tools = [ik.forward(q) for q in q0]
        pos = np.array([[p + rng.normal(0, reach, 3) for p, _q in t] for t in tools])
        quat = np.array([[geometry.quat_mul(geometry.rotvec_to_quat(rng.normal(0, 0.1, 3)), q) for _p, q in t]
                         for t in tools])
        order = rng.permutation(worlds)  # rows in another order than the worlds
        got = batch.solve(q0[order], pos[order], quat[order], worlds=order)
        for row, w in enumerate(order):
            want = lone[w].solve(q0[order][row], list(zip(pos[order][row], quat[order][row], strict=True)))
            # daqp (the lone solve's QP) stops within ~1e-9 of the minimum the closed form hits
            np.testing.assert_allclose(got[row], want, rtol=0, atol=1e-8, err_msg=f"{robot} world {w} ({spread})")
    if robot in ("widowx", "panda"):
        assert batch.qp_solved > 0  # a start beyond a limit made it bind: solved by mink's QP
