"""The weights' EMA: its decay warms up, so an early checkpoint is not mostly the random initial weights."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from dexvla.train.optim import EMA, ema_decay_at


def test_the_decay_warms_up_to_the_configured_one():
    assert ema_decay_at(0.999, 0) == pytest.approx(0.1)
    assert ema_decay_at(0.999, 10) == pytest.approx(11 / 20)
    assert ema_decay_at(0.999, 10**6) == 0.999
    assert ema_decay_at(0.9, 200) == 0.9


def test_an_early_average_has_forgotten_the_initial_weights():
    """Weights that jump from their initial 0 to 1 at the first step and stay: after 200 updates at decay 0.999 the
    average is within a few percent of 1 (without the warm-up it would be 1 - 0.999^200 = 0.18)."""
    model = nn.Linear(3, 2)
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    ema = EMA(model, 0.999)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(1.0)
    for step in range(200):
        ema.update(model, step)
    for v in ema.shadow.values():
        assert torch.all(v > 0.95)


def test_an_average_resumed_at_its_step_goes_on_as_one_run():
    torch.manual_seed(0)
    model = nn.Linear(4, 4)
    weights = [torch.randn(4, 4) for _ in range(20)]
    one, first = EMA(model, 0.99), None
    for step, w in enumerate(weights):
        with torch.no_grad():
            model.weight.copy_(w)
        one.update(model, step)
        if step == 9:
            first = {n: v.clone() for n, v in one.shadow.items()}
    two = EMA(model, 0.99)
    two.load(first)
    for step, w in enumerate(weights[10:], start=10):
        with torch.no_grad():
            model.weight.copy_(w)
        two.update(model, step)
    for n in one.shadow:
        torch.testing.assert_close(two.shadow[n], one.shadow[n], rtol=0, atol=0)
