"""A policy's chunk keeps its grippers inside the dataset's convention (the range its gripper actions span: 0 closed
.. 1 open here), however far the model's output strays; the arm dims are left as the model says. The checkpoint is
a real one from the real trainer (tests/checkpoints.py), its head pushed to extreme outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.policies.runtime import Policy
from dexvla.policies.types import Observation


def observation(policy: Policy) -> Observation:
    images = {name: np.zeros((32, 32, 3), np.uint8) for name in policy.cameras}
    return Observation(images=images, state=np.zeros(policy.dataset.state_dim, np.float32), prompt="pick up the cube")


@pytest.mark.parametrize("push", [1e3, -1e3])
def test_gripper_dims_are_clipped_to_the_datasets_range(tiny_checkpoint, push):
    policy = Policy.from_checkpoint(tiny_checkpoint, device="cpu")
    grippers = policy.dataset.gripper_dims
    low, high = policy.gripper_low, policy.gripper_high
    assert grippers == [6] and low.tolist() == [0.0] and high.tolist() == [1.0]  # the synthetic gripper: 0..1
    out = policy.model.head.out[-1]  # the OFT head's last layer: every step's normalized action is its bias
    with torch.no_grad():
        out.weight.zero_()
        out.bias.fill_(push)
    chunk = policy.act(observation(policy))
    assert chunk.gripper_dims == grippers
    np.testing.assert_array_equal(chunk.actions[:, 6], np.full(chunk.actions.shape[0], high[0] if push > 0 else low[0]))
    arm = chunk.actions[:, :5]  # x y z roll pitch (yaw, dim 5, is periodic: wrapped, not clipped)
    assert (arm > 10).all() if push > 0 else (arm < -10).all()  # not clipped: only the grippers have a convention
