"""The discrete policy's spatial readout goes into the LLM: it is added to the input of every position an action
token is predicted at, so the LLM's hidden states there depend on it (not only the logits read from them), and
greedy decoding feeds it exactly as training does."""

from __future__ import annotations

import pytest
import torch

from .helpers import batch, tiny_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ORDERS = ["forward", "reverse"]


def _llm_outputs(policy, b) -> torch.Tensor:
    """The LLM's last hidden states [B, L + A - 1, H] of one teacher-forced training pass."""
    seen = []
    handle = policy.vlm.register_forward_hook(lambda module, args, out: seen.append(out.detach().clone()))
    try:
        with torch.no_grad():
            policy(b)
    finally:
        handle.remove()
    return seen[0]


def test_the_llm_reads_the_readout_at_the_action_positions_only():
    policy, proc = tiny_policy("discrete", readout_views=2)
    policy.eval()
    b = batch(proc, n=2)
    prompt = b["input_ids"].shape[1]
    built = _llm_outputs(policy, b)
    with torch.no_grad():
        torch.nn.init.zeros_(policy.readout.mlp[-1].weight)
        torch.nn.init.zeros_(policy.readout.mlp[-1].bias)
    zeroed = _llm_outputs(policy, b)
    real = b["attention_mask"][:, :prompt - 1].bool()  # the prompt's tokens before its last (not the left padding)
    torch.testing.assert_close(built[:, :prompt - 1][real], zeroed[:, :prompt - 1][real], rtol=0, atol=0)  # causal
    changed = (built[:, prompt - 1:] - zeroed[:, prompt - 1:]).abs().amax(dim=(0, 2))
    assert (changed > 1e-4).all(), changed  # every position an action token is predicted at


@pytest.mark.parametrize("order", ORDERS)
def test_greedy_decoding_agrees_with_teacher_forcing(order):
    """Teacher forcing on the chunk greedy decoding gave predicts every one of its tokens: decoding (prompt pass,
    then one cached step a token) feeds the readout and the tokens as the training pass does."""
    policy, proc = tiny_policy("discrete", readout_views=2, bins_order=order)
    policy.eval()
    with torch.no_grad():  # a readout big enough to move the argmax
        policy.readout.mlp[-1].weight.mul_(50.0)
    b = batch(proc, n=2)
    chunk = policy.predict(b)
    with torch.no_grad():
        _, metrics = policy({**b, "actions": chunk})
    assert float(metrics["token_acc"]) == 1.0
