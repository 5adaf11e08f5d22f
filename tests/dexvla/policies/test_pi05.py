"""pi0.5's design, each part a test that fails when it is broken: knowledge insulation (the flow loss gives the VLM no
gradient, the FAST loss does), the FAST tokens a causal block the prefix does not see, the flow time reaching the
expert through its adaptive norms only, and the state reaching the VLM as tokens of its real dims. (Shapes,
determinism and a falling loss: test_policies.py; checkpoints and serving: test_fast_checkpoints.py.)"""

from __future__ import annotations

import pytest
import torch

from dexvla.policies.action_tokens import IGNORE, fast_targets
from dexvla.policies.pi05 import Pi05Config

from .helpers import batch, tiny_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def grads(policy, loss) -> dict[str, bool]:
    """Which parameter groups the loss's gradient reaches (a nonzero gradient somewhere in the group)."""
    policy.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    vlm = [p for p in policy.vlm.parameters() if p.requires_grad]
    expert = [p for m in (policy.expert, policy.action_in, policy.time_mlp, policy.action_out) for p in m.parameters()]
    return {"vlm": any(p.grad is not None and bool(p.grad.any()) for p in vlm),
            "expert": any(p.grad is not None and bool(p.grad.any()) for p in expert)}


def with_random_modulation(policy):
    """The expert's adaptive norms start at zero (every layer the identity); made random here so that the
    expert's layers take part."""
    with torch.no_grad():
        for name, p in policy.expert.named_parameters():
            if "modulation" in name:
                p.normal_(0.0, 0.05)
    return policy


def test_the_flow_loss_gives_the_vlm_no_gradient_and_the_fast_loss_does():
    policy, proc = tiny_policy("pi05")
    policy = with_random_modulation(policy)
    flow, fast, _ = policy.losses(batch(proc))
    assert grads(policy, flow) == {"vlm": False, "expert": True}
    assert grads(policy, fast) == {"vlm": True, "expert": False}
    loss, metrics = policy(batch(proc))
    assert set(metrics) == {"flow_loss", "fast_loss", "token_acc"}
    torch.testing.assert_close(loss, metrics["flow_loss"] + policy.cfg.fast_loss_weight * metrics["fast_loss"])


def test_without_fast_tokens_the_flow_loss_trains_the_vlm():
    policy, proc = tiny_policy("pi05", fast_loss_weight=0.0)
    policy = with_random_modulation(policy)
    flow, fast, _ = policy.losses(batch(proc))
    assert fast is None and policy.fast is None
    assert grads(policy, flow) == {"vlm": True, "expert": True}


@torch.no_grad()
def test_the_prefix_does_not_see_the_fast_tokens_which_are_causal():
    """The expert attends to the prefix's keys and values: they must be those inference computes without FAST
    tokens. Among the FAST tokens, a later one does not change an earlier one's hidden state."""
    policy, proc = tiny_policy("pi05")
    policy.eval()
    b = batch(proc, n=2)
    embeds, mask, _ = policy._prompt(b)
    alone, _ = policy._vlm(embeds, mask)
    targets = fast_targets(policy.fast, b, policy.cfg.fast.max_tokens)[:, :-1]
    tail = policy.vlm.embed_tokens(targets.clamp(min=0) + policy.fast_start)
    with_tail, hidden = policy._vlm(embeds, mask, tail, targets != IGNORE)
    for (k, v), (k2, v2) in zip(alone, with_tail):
        torch.testing.assert_close(k, k2)
        torch.testing.assert_close(v, v2)
    changed = tail.clone()
    changed[:, -1] += 1.0  # the last FAST input
    _, hidden2 = policy._vlm(embeds, mask, changed, targets != IGNORE)
    p = mask.shape[1]
    torch.testing.assert_close(hidden[:, :p + tail.shape[1] - 1], hidden2[:, :p + tail.shape[1] - 1])
    assert not torch.allclose(hidden[:, -1], hidden2[:, -1])


@torch.no_grad()
def test_the_flow_time_reaches_the_expert_through_its_norms_only():
    """pi0.5 does not concatenate the time to the action tokens: with the adaptive norms' projections at zero the
    velocity is the same at every time; with them random it is not."""
    policy, proc = tiny_policy("pi05")
    policy.eval()
    b = batch(proc, n=2)
    kv, pmask, _ = policy._prefix(b)
    mask, rope = policy._suffix_layout(pmask)
    x = torch.randn(2, policy.cfg.horizon, policy.cfg.action_dim)

    def v(t: float) -> torch.Tensor:
        return policy._velocity(x, torch.full((2,), t), policy._state(b), kv, mask, rope, None)

    torch.testing.assert_close(v(0.1), v(0.9))
    with_random_modulation(policy)
    assert not torch.allclose(v(0.1), v(0.9), atol=1e-5)


@torch.no_grad()
def test_the_state_reaches_the_vlm_as_tokens_of_its_real_dims():
    policy, proc = tiny_policy("pi05")
    policy = with_random_modulation(policy).eval()
    b = batch(proc, n=2)
    embeds, mask, _ = policy._prompt(b)
    assert embeds.shape[1] == b["input_ids"].shape[1] + policy.cfg.action_dim  # one token per (padded) state dim
    assert mask[:, -1].all()  # the <|action|> query still ends every row

    def predict(batch_):
        return policy.predict(batch_, generator=torch.Generator().manual_seed(0))

    base = predict(b)
    real, padded = b["state"].clone(), b["state"].clone()
    real[:, 0] = -real[:, 0] + 0.5  # a real dim moves to another bin
    padded[:, -1] = 0.9  # a padded dim (state_dim_mask False)
    assert not b["state_dim_mask"][:, -1].any()
    assert not torch.allclose(predict({**b, "state": real}), base)
    torch.testing.assert_close(predict({**b, "state": padded}), base)
    off, _ = tiny_policy("pi05", use_state=False)
    assert off._prompt(b)[0].shape[1] == b["input_ids"].shape[1]


@pytest.mark.parametrize("field, value, message", [
    ("fast_loss_weight", -1.0, "model.fast_loss_weight must be >= 0, got -1.0"),
    ("state_bins", 1, "model.state_bins must be >= 2, got 1"),
    ("flow_steps", 0, "model.flow_steps must be >= 1, got 0"),
])
def test_bad_settings_name_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        Pi05Config(**{field: value})
