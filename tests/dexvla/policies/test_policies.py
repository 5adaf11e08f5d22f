"""Every policy: a training step reaches every trainable parameter, predict gives [B, T, D] and is
deterministic under a seeded generator, and a few steps on one batch cut the loss."""

from __future__ import annotations

import pytest
import torch

from dexvla.policies.base import POLICIES
from dexvla.policies.registry import policy_class

from .helpers import batch, tiny_policy

NAMES = ["discrete", "cogact", "oft", "pi0", "memvla", "pi05"]
# every policy, the discrete policy with FAST action tokens, OFT with a spatial readout: (name, config overrides)
CASES = {**{n: (n, {}) for n in NAMES}, "discrete_fast": ("discrete", {"action_tokenizer": "fast"}),
         "oft_readout": ("oft", {"readout_views": 2})}
# every policy with a spatial readout, for the tests of wiring (gradients, determinism); whether it learns with one:
# tests/dexvla/models/test_readout.py
WIRED = {**CASES, **{f"{n}_readout": (n, {"readout_views": 2}) for n in NAMES}}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_registry_knows_every_policy():
    policy_class("cogact")
    assert sorted(POLICIES) == sorted(NAMES)
    with pytest.raises(KeyError, match="unknown policy 'nope'"):
        policy_class("nope")


@pytest.mark.parametrize("case", sorted(WIRED))
def test_gradients_reach_every_trainable_parameter(case):
    name, overrides = WIRED[case]
    policy, proc = tiny_policy(name, **overrides, **({"use_film": True} if name == "oft" else {}))
    loss, _ = policy(batch(proc))
    assert torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing


@pytest.mark.parametrize("case", sorted(WIRED))
def test_predict_shape_and_determinism(case):
    name, overrides = WIRED[case]
    policy, proc = tiny_policy(name, **overrides)
    policy.eval()
    b = batch(proc, n=2)
    outs = []
    for _ in range(2):
        policy.reset()
        outs.append(policy.predict(b, generator=torch.Generator().manual_seed(3)))
    assert outs[0].shape == (2, 4, 16)
    assert torch.isfinite(outs[0]).all()
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


@pytest.mark.parametrize("case", sorted(CASES))
def test_loss_falls_on_one_batch(case):
    name, overrides = CASES[case]
    torch.manual_seed(0)
    policy, proc = tiny_policy(name, **overrides)
    b = batch(proc)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        loss, _ = policy(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses


def test_freeze_groups():
    policy, proc = tiny_policy("cogact", freeze=["vision", "llm"])
    policy.apply_freeze()
    groups = policy.param_groups()
    assert all(not p.requires_grad for p in groups["vision"] + groups["llm"])
    assert all(p.requires_grad for p in groups["projector"] + groups["head"])
    n_all = sum(1 for _ in policy.parameters())
    assert sum(len(g) for g in groups.values()) == n_all  # the groups partition the parameters


def test_memvla_session_state_parks_and_resumes_an_episode():
    """A server interleaving two episodes (park A, run B, resume A) gives A the chunks it gets alone."""
    policy, proc = tiny_policy("memvla")
    policy.eval()
    policy.cfg.memory_stride = 1  # every frame is stored
    frames = [batch(proc, n=1, seed=s) for s in range(4)]
    for i, f in enumerate(frames):  # A's frames 0 and 1, then B's
        f["frame"] = torch.tensor([i % 2])

    def run(b):
        return policy.predict(b, generator=torch.Generator().manual_seed(0))

    policy.reset()
    alone = [run(frames[0]), run(frames[1])]
    policy.reset()
    first = run(frames[0])
    parked = policy.session_state()
    policy.load_session_state(None)  # episode B from scratch
    run(frames[2])
    run(frames[3])
    policy.load_session_state(parked)
    second = run(frames[1])
    torch.testing.assert_close(first, alone[0])
    torch.testing.assert_close(second, alone[1])
    assert policy.memory.bank._lengths.tolist() == [2]  # A's two frames, none of B's
    policy.load_session_state(None)
    run(frames[1])
    assert policy.memory.bank._lengths.tolist() == [1]
