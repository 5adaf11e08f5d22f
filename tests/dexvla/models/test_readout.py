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

from ..policies.helpers import IMAGE, batch, samples, tiny_policy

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


# ---------------------------------------------------------------------------------------------- the readout's query
def test_a_query_needs_a_readout_and_a_policy_that_has_one():
    with pytest.raises(ValueError, match="model.readout_query needs a readout"):
        CogACTConfig(readout_query=True)
    with pytest.raises(ValueError, match="the oft policy has no prompt query for its readout"):
        tiny_policy("oft", readout_views=1, readout_query=True)
    with pytest.raises(ValueError, match="built with a query and is given none"):
        SpatialReadout(4, 8, 2, 16, query_width=3)(torch.zeros(1, 4, 8))
    with pytest.raises(ValueError, match="built without a query and is given one"):
        SpatialReadout(4, 8, 2, 16)(torch.zeros(1, 4, 8), torch.zeros(1, 3))


def _ordered_pick(query: bool, steps: int = 300) -> tuple[float, float]:
    """(held-out error, mean-predictor error) of a readout taught to give the place of the first-named of two
    coloured tokens among eight, the order given only as which of two query vectors comes with the sample."""
    torch.manual_seed(0)
    readout = SpatialReadout(8, 4, 4, 16, query_width=6 if query else 0)
    head = torch.nn.Linear(16, 1)
    orders = torch.randn(2, 6)

    def samples(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feats = 0.05 * torch.randn(n, 8, 4)
        places = torch.stack([torch.randperm(8)[:2] for _ in range(n)])  # where colour 0 and colour 1 are
        rows = torch.arange(n)
        feats[rows, places[:, 0], 0] += 1.0
        feats[rows, places[:, 1], 1] += 1.0
        order = torch.randint(0, 2, (n,))
        return feats, orders[order], places[rows, order].float() / 7

    opt = torch.optim.Adam([*readout.parameters(), *head.parameters()], lr=3e-3)
    for _ in range(steps):
        f, q, target = samples(64)
        loss = (head(readout(f, q if query else None))[:, 0] - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    f, q, target = samples(512)
    with torch.no_grad():
        pred = head(readout(f, q if query else None))[:, 0]
    return float((pred - target).abs().mean()), float((target - target.mean()).abs().mean())


def test_a_query_lets_the_readout_read_what_the_instruction_names(one_torch_thread):
    """Which of two things to read is only in the query: with it the readout finds the named one, without it no
    better than halfway between the two."""
    with_query, blind = _ordered_pick(query=True)
    without, _ = _ordered_pick(query=False)
    assert with_query < 0.35 * without, (with_query, without, blind)


@pytest.mark.parametrize("name", ["cogact", "memvla"])
def test_a_policys_readout_is_queried_by_the_prompts_last_hidden_state(name):
    """The condition changes with the prompt's word order through the readout's query (its FiLM starts at the
    identity, so a fresh one reads as the plain readout), and the condition's gradient reaches the query's weights
    (the DiT starts adaLN-zero: the loss reads the condition once it has trained)."""
    policy, proc = tiny_policy(name, readout_views=2, readout_query=True)
    film = policy.readout.film
    assert film is not None and not film.weight.any()

    def condition(prompt: str) -> torch.Tensor:
        return _seeded_loss(policy, proc.collate([proc({**s, "prompt": prompt}) for s in samples(2)]))

    policy.eval()
    before = condition("press red then blue") - condition("press blue then red")
    with torch.no_grad():
        torch.nn.init.normal_(film.weight, std=0.5)
    after = condition("press red then blue") - condition("press blue then red")
    assert (after - before).abs().max() > 1e-3  # the word order reaches the readout through its query
    policy.train()
    torch.nn.init.zeros_(film.weight)
    b = batch(proc, n=2)
    cond = policy.cognition(b) if name == "cogact" else policy.tokens(b)[0]
    cond.pow(2).sum().backward()
    assert film.weight.grad is not None and film.weight.grad.abs().sum() > 0
