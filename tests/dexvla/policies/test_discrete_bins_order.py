"""The discrete policy's ``bins_order``: reverse order is forward order on the time-flipped chunk, in training (the
loss, padded steps included) and in decoding (the same tokens, assigned to the steps from the last back)."""

from __future__ import annotations

import pytest
import torch

from dexvla.policies.discrete import DiscreteConfig

from .helpers import batch, tiny_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _flipped(b: dict) -> dict:
    return {**b, "actions": b["actions"].flip(1), "action_is_pad": b["action_is_pad"].flip(1)}


def test_reverse_order_trains_on_the_last_step_first():
    forward, proc = tiny_policy("discrete")
    reverse, _ = tiny_policy("discrete", bins_order="reverse")
    reverse.load_state_dict(forward.state_dict())
    b = batch(proc)
    assert b["action_is_pad"].any() and not b["action_is_pad"].all()  # padded steps take part
    loss, metrics = reverse(b)
    want, want_metrics = forward(_flipped(b))
    torch.testing.assert_close(loss, want)
    torch.testing.assert_close(metrics["token_acc"], want_metrics["token_acc"])
    assert not torch.allclose(loss, forward(b)[0])  # the order is not a no-op


def test_reverse_order_decodes_the_last_step_first():
    forward, proc = tiny_policy("discrete")
    reverse, _ = tiny_policy("discrete", bins_order="reverse")
    reverse.load_state_dict(forward.state_dict())
    forward.eval()
    reverse.eval()
    b = batch(proc, n=2)
    out = forward.predict(b)
    assert not torch.equal(out, out.flip(1))
    torch.testing.assert_close(reverse.predict(b), out.flip(1), rtol=0, atol=0)


def test_unknown_order_is_refused():
    with pytest.raises(ValueError, match="model.bins_order must be one of forward, reverse, got 'up'"):
        DiscreteConfig(bins_order="up")
