"""Regional compilation (trainer.compile) and the training loop's optimizer step."""

from __future__ import annotations

import math

import pytest
import torch

from dexvla.config import OptimizerConfig, TrainerConfig
from dexvla.train.compile import compile_blocks, wants_compile
from dexvla.train.dist import DistInfo
from dexvla.train.loop import Window, train_step
from dexvla.train.optim import make_optimizer
from tests.dexvla.policies.helpers import batch, tiny_policy

CPU = DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"), backend=None)


@pytest.mark.parametrize("name", ["cogact", "pi0", "memvla"])
def test_blocks_are_every_repeated_layer(name):
    policy, _ = tiny_policy(name)
    blocks = policy.blocks()
    vision, llm = list(policy.vlm.vision.layers), list(policy.vlm.decoder.layers)
    assert blocks[:len(vision)] == vision
    assert blocks[len(vision):len(vision) + len(llm)] == llm
    head = blocks[len(vision) + len(llm):]
    assert head and all(any(b is m for h in policy.head_modules() for m in h.modules()) for b in head)
    assert not any(b is m for b in head for m in policy.vlm.modules())
    if name == "pi0":
        assert all(type(b).__name__ == "ExpertLayer" for b in head)


def test_compile_modes():
    assert not wants_compile("auto", torch.device("cpu"))
    assert wants_compile("auto", torch.device("cuda"))
    assert wants_compile("blocks", torch.device("cpu"))
    assert not wants_compile("none", torch.device("cuda"))
    assert not wants_compile("auto", torch.device("cuda"), sharded=True)
    assert wants_compile("blocks", torch.device("cuda"), sharded=True)
    with pytest.raises(ValueError, match="trainer.compile"):
        TrainerConfig(compile="jit")


def test_train_step_and_window():
    """train_step returns device tensors; the window averages them and names the step of a NaN loss."""
    policy, proc = tiny_policy("cogact")
    policy.train()
    opt = make_optimizer(policy, OptimizerConfig(lr=1e-2))
    window = Window()
    window.add(3, train_step(policy, policy, [batch(proc, 4), batch(proc, 4, seed=1)], opt, TrainerConfig(), CPU))
    means = window.means()
    assert set(means) == {"loss", "grad_norm"} and all(math.isfinite(v) for v in means.values())
    b = batch(proc, 4)
    b["actions"] = torch.full_like(b["actions"], float("nan"))
    window.add(4, train_step(policy, policy, [batch(proc, 4)], opt, TrainerConfig(), CPU))
    window.add(5, train_step(policy, policy, [b], opt, TrainerConfig(), CPU))
    with pytest.raises(FloatingPointError, match="step 5: the loss is nan"):
        window.check()
    window = Window()  # a finite loss whose gradients are not (e.g. another rank's NaN, all-reduced)
    window.add(8, {"loss": [torch.tensor(0.5)], "grad_norm": [torch.tensor(float("inf"))]})
    with pytest.raises(FloatingPointError, match="step 8: the gradient norm is inf"):
        window.check()


@pytest.mark.slow
def test_compiled_blocks_match_eager():
    """The compiled policy computes the same loss and gradients, and keeps its parameter names."""
    policy, proc = tiny_policy("cogact")
    policy.train()
    b = batch(proc, 4)
    names = list(policy.state_dict())

    def loss_and_grads():
        policy.zero_grad(set_to_none=True)
        torch.manual_seed(0)
        loss, _ = policy(b)
        loss.backward()
        return float(loss), {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    eager_loss, eager_grads = loss_and_grads()
    assert compile_blocks(policy) == len(policy.blocks())
    loss, grads = loss_and_grads()
    assert list(policy.state_dict()) == names
    assert loss == pytest.approx(eager_loss, rel=1e-5)
    assert grads.keys() == eager_grads.keys()
    for n, g in grads.items():
        torch.testing.assert_close(g, eager_grads[n], rtol=1e-4, atol=1e-6, msg=n)
