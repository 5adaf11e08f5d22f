"""The spatial readout (dexvla.models.readout) in OFT: its settings are checked, it is part of the prediction, and it
carries where something is in a view to the head, which a tiny OFT without it learns far more slowly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.models.readout import SpatialReadout
from dexvla.models.vlm import VLMConfig
from dexvla.policies.oft import OFTConfig
from dexvla.policies.processor import Processor

from ..policies.helpers import IMAGE, batch, tiny_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("field, value, message", [("readout_views", -1, "model.readout_views must be >= 0"),
                                                   ("readout_dim", 0, "model.readout_dim must be >= 1")])
def test_bad_settings_are_refused_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        OFTConfig(**{field: value})


def test_a_batch_with_other_views_than_the_readout_reads_is_refused():
    policy, proc = tiny_policy("oft", readout_views=1)
    with pytest.raises(ValueError, match="model.readout_views is 1, the batch holds 2 views"):
        policy.predict(batch(proc, n=2))
    with pytest.raises(ValueError, match="built for 4 image tokens a sample, got 8"):
        SpatialReadout(4, 8, 2, 16)(torch.zeros(1, 8, 8))


def test_the_readout_is_added_to_every_action_slot():
    policy, proc = tiny_policy("oft", readout_views=2)
    policy.eval()
    b = batch(proc, n=2)
    with_readout = policy.predict(b)
    torch.nn.init.zeros_(policy.readout.mlp[-1].weight)
    torch.nn.init.zeros_(policy.readout.mlp[-1].bias)
    policy.cfg.readout_views = 0  # the same weights read without it
    without = policy.predict(b)
    policy.cfg.readout_views = 2
    torch.testing.assert_close(policy.predict(b), without)
    assert (with_readout - without).abs().max() > 1e-3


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
