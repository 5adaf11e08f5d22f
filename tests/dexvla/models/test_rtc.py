"""Real-time chunking inside the flow sampler: the soft mask, and guided Euler sampling that inpaints the frozen
prefix while leaving what the mask does not cover as plain sampling gives it (on a flow whose answer is known,
and on a tiny pi0)."""

from __future__ import annotations

import math

import pytest
import torch

from dexvla.models.flow import euler_sample
from dexvla.models.rtc import guidance_weight, guided_euler_sample, soft_mask

from ..policies.helpers import batch, tiny_policy


def test_the_soft_mask_freezes_the_delay_and_decays_over_the_overlap():
    w = soft_mask(horizon=10, delay=3, overlap=7)
    assert w[:3].tolist() == [1.0, 1.0, 1.0] and w[7:].tolist() == [0.0, 0.0, 0.0]
    inner = w[3:7]
    assert all(0 < x < 1 for x in inner) and all(a > b for a, b in zip(inner, inner[1:]))
    c = 4 / 5  # the first decaying step
    assert inner[0].item() == pytest.approx(c * math.expm1(c) / math.expm1(1.0))
    assert soft_mask(4, 0, 0).tolist() == [0.0] * 4
    with pytest.raises(ValueError, match="delay <= overlap <= horizon"):
        soft_mask(4, 3, 2)


def test_the_guidance_weight_is_capped_and_vanishes_at_the_data_end():
    assert guidance_weight(1.0) == 5.0 and guidance_weight(0.0) == 0.0
    assert guidance_weight(0.2) == pytest.approx(min(5.0, 0.2 / (0.8 * (0.2 ** 2 / (0.8 ** 2 + 0.2 ** 2)))))


def gaussian_velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The exact velocity of the flow from N(0, I) noise (t = 1) to N(0, I) data (t = 0)."""
    t = t[:, None, None]
    return (2 * t - 1) * x / (t ** 2 + (1 - t) ** 2)


def test_guidance_pulls_the_masked_actions_to_the_target_and_leaves_the_rest_alone():
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(4, 8, 3, generator=g)
    target = torch.full((4, 8, 3), 1.5)
    w = soft_mask(8, 2, 5)[None, :, None].expand(4, 8, 3).clone()
    free = euler_sample(gaussian_velocity, noise, 10)
    guided = guided_euler_sample(gaussian_velocity, noise, 10, target, w)
    assert (guided[:, :2] - 1.5).abs().max() < 0.15  # the frozen delay: on the previous chunk
    assert (free[:, :2] - 1.5).abs().max() > 1.0
    # the data's dims are independent here: where the mask is 0, exactly what plain sampling gives
    torch.testing.assert_close(guided[:, 5:], free[:, 5:], rtol=0, atol=1e-6)
    # all weights 0: plain sampling
    torch.testing.assert_close(guided_euler_sample(gaussian_velocity, noise, 10, target, torch.zeros(1)), free)


@pytest.mark.parametrize("name", ["pi0", "pi05"])
def test_a_tiny_flow_policy_inpaints_its_frozen_prefix(name):
    torch.manual_seed(0)
    policy, proc = tiny_policy(name)
    assert policy.inpaints
    policy.eval()
    b = batch(proc, n=2)
    noise = torch.randn(2, 4, 16, generator=torch.Generator().manual_seed(1))
    free = policy.predict(b, noise=noise)
    target = free + 0.8  # a previous chunk the free sample does not match
    weights = soft_mask(4, 2, 3)[None, :, None].expand(2, 4, 16)
    guided = policy.predict({**b, "rtc_target": target, "rtc_weights": weights}, noise=noise)
    err_free = (free[:, :2] - target[:, :2]).abs().mean()
    err = (guided[:, :2] - target[:, :2]).abs().mean()
    assert err < 0.25 * err_free, (err, err_free)
    assert torch.isfinite(guided).all() and guided.shape == free.shape
