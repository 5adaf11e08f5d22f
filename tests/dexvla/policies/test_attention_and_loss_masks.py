"""The attention structure each policy's design rests on, and loss masks that keep padding out of training:
each test fails when its structure is broken (a causal block where the design has a bidirectional one, padded
action dims or steps that carry loss)."""

from __future__ import annotations

import pytest
import torch

from dexvla.policies.loss import masked_action_loss

from .helpers import batch, tiny_policy


@torch.no_grad()
def test_oft_action_slots_form_one_bidirectional_block():
    """OpenVLA-OFT decodes the chunk in parallel: the first step's action depends on the last step's slot."""
    policy, proc = tiny_policy("oft")
    policy.eval()
    b = batch(proc, n=2)
    before = policy._actions(b)
    policy.slots[-1] += torch.randn_like(policy.slots[-1])  # only the last step's learned slot changes
    after = policy._actions(b)
    assert not torch.allclose(before[:, 0], after[:, 0], atol=1e-6), "step 0 does not see the last slot"
    assert not torch.allclose(before[:, -1], after[:, -1], atol=1e-6)


@torch.no_grad()
def test_oft_prompt_does_not_see_the_action_block():
    """The block comes after the causal prompt: the prompt's own hidden states do not depend on the slots."""
    policy, proc = tiny_policy("oft", use_proprio=False)
    policy.eval()
    b = batch(proc, n=1)
    captured = []
    hook = policy.vlm.decoder.layers[-1].register_forward_hook(lambda m, i, o: captured.append(
        (o[0] if isinstance(o, tuple) else o).clone()))
    policy._actions(b)
    policy.slots += torch.randn_like(policy.slots)
    policy._actions(b)
    hook.remove()
    prompt_len = b["input_ids"].shape[1]
    torch.testing.assert_close(captured[0][:, :prompt_len], captured[1][:, :prompt_len])


@torch.no_grad()
def test_pi0_prefix_is_bidirectional():
    """pi0 attends over its prefix (images + prompt) in both directions: the first token's keys in a later layer
    depend on the last prompt token."""
    policy, proc = tiny_policy("pi0")
    policy.eval()
    b = batch(proc, n=1)
    kv, mask, _ = policy._prefix(b)
    last = int(mask[0].nonzero().max())
    ids = b["input_ids"].clone()
    words = proc.tokenizer("stack green blue", add_special_tokens=False)["input_ids"]
    ids[0, last] = next(w for w in words if w != int(ids[0, last]))
    kv2, _, _ = policy._prefix({**b, "input_ids": ids})
    first = int(mask[0].nonzero().min())
    k, k2 = kv[1][0], kv2[1][0]  # layer 1's keys, [B, heads, L, head_dim]
    assert not torch.allclose(k[0, :, first], k2[0, :, first], atol=1e-6), "the prefix is causal"


def test_masked_action_loss_averages_real_targets_only():
    err = torch.ones(2, 3, 4)
    err[:, :, 3] = 1000.0  # a padded dim
    err[1, 2] = -1000.0  # a padded step
    b = {"action_dim_mask": torch.tensor([[True, True, True, False]] * 2),
         "action_is_pad": torch.tensor([[False, False, False], [False, False, True]])}
    assert masked_action_loss(err, b) == 1.0


def randomized(policy):
    """The policy with its zero-initialized parameters (DiT's adaLN-zero output layers, ...) made random, so that
    every output depends on its inputs."""
    with torch.no_grad():
        for p in policy.parameters():
            if p.numel() > 1 and not p.any():
                p.normal_(0.0, 0.05)
    return policy


def loss(policy, b) -> torch.Tensor:
    torch.manual_seed(0)  # the same noise and timesteps for every call
    with torch.no_grad():
        return policy(b)[0]


FAST = {"action_tokenizer": "fast"}  # the discrete policy with FAST action tokens


@pytest.mark.parametrize("name, overrides", [("cogact", {}), ("discrete", {}), ("discrete", FAST), ("memvla", {}),
                                             ("oft", {}), ("pi0", {}), ("pi05", {})])
def test_padding_carries_no_loss(name, overrides):
    """The loss counts real dims of real steps only: with the batch's masks cleared (padded dims and steps made
    real) it changes, for every policy."""
    policy, proc = tiny_policy(name, **overrides)
    policy = randomized(policy).eval()
    b = batch(proc, n=4)
    assert not b["action_dim_mask"].all() and b["action_is_pad"].any()  # the batch has both kinds of padding
    base = loss(policy, b)
    assert base != loss(policy, {**b, "action_dim_mask": torch.ones_like(b["action_dim_mask"])})
    assert base != loss(policy, {**b, "action_is_pad": torch.zeros_like(b["action_is_pad"])})


@pytest.mark.parametrize("name, overrides", [("discrete", {}), ("discrete", FAST), ("oft", {})])
def test_padded_targets_may_hold_anything(name, overrides):
    """Where targets are not model inputs (regression, tokens of real dims; FAST tokens of the real dims with the
    padded steps holding the last real one), padded targets do not touch the loss. (The flow and diffusion policies
    read noised targets as inputs: their padded dims are zeros by the data pipeline, as in training.)"""
    policy, proc = tiny_policy(name, **overrides)
    policy = randomized(policy).eval()
    b = batch(proc, n=4)
    junk = b["actions"].clone()
    junk[~b["action_dim_mask"][:, None, :].expand_as(junk)] = 7.0
    junk[b["action_is_pad"]] = -5.0
    assert torch.equal(loss(policy, b), loss(policy, {**b, "actions": junk}))


@pytest.mark.parametrize("key", ["action_dim_mask", "action_is_pad"])
def test_a_batch_without_its_masks_is_refused(key):
    """A pipeline that drops a mask must not train on padding silently."""
    policy, proc = tiny_policy("oft")
    b = batch(proc, n=2)
    del b[key]
    with pytest.raises(KeyError, match=f"lacks '{key}'"):
        policy(b)
