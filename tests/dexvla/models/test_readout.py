"""The spatial readout (dexvla.models.readout, ``model.readout_views`` of every policy): its settings are checked, it
is part of every policy's prediction, and it carries where something is in a view to the head, which a tiny OFT
without it learns far more slowly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.models.readout import SpatialReadout
from dexvla.models.vlm import VLMConfig
from dexvla.config import ConfigError
from dexvla.policies.base import resolve_readout_views
from dexvla.policies.cogact import CogACTConfig
from dexvla.policies.oft import OFTConfig
from dexvla.policies.pi05 import Pi05Config
from dexvla.policies.processor import Processor

from ..policies.helpers import IMAGE, batch, tiny_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


POLICIES = ["discrete", "cogact", "oft", "pi0", "memvla", "pi05"]


@pytest.mark.parametrize("config", [OFTConfig, CogACTConfig, Pi05Config])
@pytest.mark.parametrize("field, value, message", [("readout_views", -2, "model.readout_views must be >= 0"),
                                                   ("readout_dim", 0, "model.readout_dim must be >= 1")])
def test_bad_settings_are_refused_naming_the_field(config, field, value, message):
    with pytest.raises(ValueError, match=message):
        config(**{field: value})


def test_the_datas_views_are_resolved_before_the_policy_is_built():
    cfg = OFTConfig(readout_views=-1)
    with pytest.raises(ValueError, match="resolve it before the policy is built"):
        tiny_policy("oft", readout_views=-1)
    resolve_readout_views(cfg, 3)
    assert cfg.readout_views == 3
    resolve_readout_views(cfg, 3)  # an explicit number that fits the data stays
    with pytest.raises(ConfigError, match="model.readout_views is 3, the training data gives the model 2 views"):
        resolve_readout_views(cfg, 2)
    off = OFTConfig()
    resolve_readout_views(off, 2)
    assert off.readout_views == 0


def test_a_batch_with_other_views_than_the_readout_reads_is_refused():
    policy, proc = tiny_policy("oft", readout_views=1)
    with pytest.raises(ValueError, match="model.readout_views is 1, the batch holds 2 views"):
        policy.predict(batch(proc, n=2))
    with pytest.raises(ValueError, match="built for 4 image tokens a sample, got 8"):
        SpatialReadout(4, 8, 2, 16)(torch.zeros(1, 8, 8))


# the policies whose untrained output reads their condition: CogACT's and MemoryVLA's DiT starts adaLN-zero (its
# output ignores the condition until trained), so for those two the condition itself is compared, the one their
# loss and their sampler both read
UNCLIPPED = ["discrete", "oft", "pi0", "pi05"]


def _readout_effect(name: str, run) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``run(policy, batch)`` with the readout as built (its output scaled up 50x), zeroed, and switched off."""
    policy, proc = tiny_policy(name, readout_views=2, **({"fast_loss_weight": 0.0} if name == "pi05" else {}))
    policy.eval()
    b = batch(proc, n=2)
    with torch.no_grad():  # big enough to move a bin decoder's argmax too
        policy.readout.mlp[-1].weight.mul_(50.0)
    out = [run(policy, b)]
    torch.nn.init.zeros_(policy.readout.mlp[-1].weight)
    torch.nn.init.zeros_(policy.readout.mlp[-1].bias)
    out.append(run(policy, b))
    policy.cfg.readout_views = 0  # the same weights read without it
    out.append(run(policy, b))
    return out[0], out[1], out[2]


def _seeded_loss(policy, b) -> torch.Tensor:
    torch.manual_seed(4)
    with torch.no_grad():
        if policy.name == "cogact":
            return policy.cognition(b)
        if policy.name == "memvla":
            return policy.tokens(b)[0]
        return policy(b)[0]


def _seeded_chunk(policy, b) -> torch.Tensor:
    policy.reset()
    return policy.predict(b, generator=torch.Generator().manual_seed(5))


@pytest.mark.parametrize("name", POLICIES)
def test_the_readout_is_part_of_every_policys_loss(name):
    """Zeroing the readout's output gives what the same weights give without one; with it the loss (CogACT's and
    MemoryVLA's condition) moves."""
    with_readout, zeroed, without = _readout_effect(name, _seeded_loss)
    torch.testing.assert_close(zeroed, without)
    assert (with_readout - without).abs().max() > 1e-3


@pytest.mark.parametrize("name", UNCLIPPED)
def test_the_readout_is_part_of_every_policys_prediction(name):
    with_readout, zeroed, without = _readout_effect(name, _seeded_chunk)
    torch.testing.assert_close(zeroed, without)
    assert (with_readout - without).abs().max() > 1e-3


def test_under_knowledge_insulation_the_readout_does_not_train_the_tower():
    """pi0.5's flow loss stops at the VLM: through the readout too."""
    policy, proc = tiny_policy("pi05", readout_views=2)
    b = batch(proc)
    flow, _, _ = policy.losses(b)
    flow.backward()
    assert all(p.grad is None for p in policy.vlm.vision.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.readout.parameters())


def _square(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A grey view with a white 16-pixel square somewhere; the square's centre in [-1, 1]^2."""
    img = np.full((size, size, 3), 90, np.uint8)
    y, x = rng.integers(0, size - 16, 2)
    img[y:y + 16, x:x + 16] = 255
    return img, (np.array([x, y]) + 8) / size * 2 - 1


def _localization_error(readout_views: int, steps: int = 120) -> tuple[float, float]:
    """(held-out error, mean-predictor error) of a tiny OFT taught to put the first two action dims at a square's
    position in its 64-pixel view."""
    torch.manual_seed(0)
    size = 2 * IMAGE
    policy, proc = tiny_policy("oft", readout_views=readout_views, use_proprio=False, vlm=VLMConfig(image_size=size))
    proc = Processor(proc.tokenizer, ["main"], policy.vlm.tokens_per_image, size)
    rng = np.random.default_rng(0)

    def samples(n: int) -> tuple[dict, torch.Tensor]:
        out, where = [], []
        for i in range(n):
            img, pos = _square(rng, size)
            act = np.zeros((4, 16), np.float32)
            act[:, :2] = pos
            out.append({"images": {"main": img}, "prompt": "find the square", "state": np.zeros(16, np.float32),
                        "actions": act, "action_is_pad": np.zeros(4, bool), "action_dim_mask": np.arange(16) < 2,
                        "state_dim_mask": np.arange(16) < 2, "episode": i, "frame": 0})
            where.append(pos)
        return proc.collate([proc(s) for s in out]), torch.tensor(np.array(where), dtype=torch.float32)

    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    for _ in range(steps):
        b, _ = samples(16)
        loss, _ = policy(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    test, where = samples(64)
    with torch.no_grad():
        pred = policy.predict(test)[:, 0, :2]
    return float((pred - where).norm(dim=-1).mean()), float((where - where.mean(0)).norm(dim=-1).mean())


def test_the_readout_carries_where_a_thing_is_to_the_head():
    err, blind = _localization_error(readout_views=1)
    assert err < 0.5 * blind, (err, blind)


def test_the_readout_trains_with_the_head_once():
    policy, _ = tiny_policy("oft", readout_views=2)
    groups = policy.param_groups()
    readout = {id(p) for p in policy.readout.parameters()}
    head = [id(p) for p in groups["head"]]
    assert readout <= set(head) and len(head) == len(set(head))
