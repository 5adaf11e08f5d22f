"""The processor (tokens, image slots, left padding), block masks, the pi0 prefix keys/values, binning."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from dexvla.models.flow import PrefixKV, euler_sample, flow_target, sample_time
from dexvla.models.vlm import block_mask, cache_layer, new_cache, positions, roll_rows
from dexvla.policies.discrete import decode_bins, encode_bins

from .helpers import batch, samples, tiny_policy


def test_processor_layout():
    policy, proc = tiny_policy("cogact")
    b = batch(proc, n=3)
    ids, mask = b["input_ids"], b["attention_mask"]
    assert b["pixels"].shape == (3, 2, 32, 32, 3) and b["pixels"].dtype == torch.uint8  # views resized, uint8
    assert (ids == proc.image_pad_id).sum(1).tolist() == [proc.image_tokens] * 3  # 2 views x 4 patches
    assert (ids[:, -1] == proc.query_id).all()  # every row ends with the action query (left padding)
    assert mask[:, -1].all() and not mask.all()  # prompts differ in length
    assert (ids[~mask] == proc.pad_id).all()
    assert proc.collate([proc(s) for s in samples(2)], pad_to=proc.max_length)["input_ids"].shape[1] == proc.max_length


def test_processor_takes_torch_views_where_they_are():
    """Views given as torch tensors (an evaluator's device cameras) are stacked and resized as tensors on their device,
    to the pixels numpy views give; one numpy view among tensors joins them; a tensor of another dtype is refused."""
    _, proc = tiny_policy("cogact")
    s = samples(1)[0]
    want = proc(s)["pixels"]
    views = {k: torch.from_numpy(np.asarray(v)) for k, v in s["images"].items()}
    assert torch.equal(proc({**s, "images": views})["pixels"], want)
    first = next(iter(views))
    mixed = {**views, first: np.asarray(s["images"][first])}
    assert torch.equal(proc({**s, "images": mixed})["pixels"], want)
    with pytest.raises(ValueError, match=f"image '{first}' must be uint8 HxWx3, got torch.float32"):
        proc({**s, "images": {**views, first: views[first].float()}})


def test_processor_errors_and_truncation(caplog):
    _, proc = tiny_policy("oft")
    s = samples(1)[0]
    with pytest.raises(KeyError, match="no image 'wrist'"):
        proc({**s, "images": {"main": s["images"]["main"]}})
    with pytest.raises(ValueError, match="must be uint8 HxWx3"):
        proc({**s, "images": {**s["images"], "main": np.zeros((8, 8), np.uint8)}})
    proc.max_prompt_tokens = 6
    with caplog.at_level(logging.WARNING):
        ids = proc({**s, "prompt": "pick " * 50})["input_ids"]
    assert "truncated" in caplog.text and len(ids) <= proc.max_length


def test_block_mask_semantics():
    valid = torch.tensor([[False, True, True, True, True]])
    causal = block_mask(valid, torch.ones(5, dtype=torch.long))[0, 0]
    assert causal[4].tolist() == [False, True, True, True, True] and causal[2].tolist() == [False, True, True, False,
                                                                                            False]
    assert causal[0].tolist() == [True, False, False, False, False]  # a pad row sees itself only
    prefix = block_mask(valid, torch.tensor([1, 0, 0, 1, 0]))[0, 0]  # [pad, p, p | a, a]
    assert prefix[1].tolist() == [False, True, True, False, False]  # the prefix is bidirectional, blind to actions
    assert prefix[3].tolist() == [False, True, True, True, True]  # actions see all, each other too


def test_prompts_and_images_must_agree():
    policy, proc = tiny_policy("cogact")
    b = batch(proc, 2)
    b["pixels"] = b["pixels"][:, :1]  # one view, but the prompts hold slots for two
    with pytest.raises(ValueError, match=r"image slots, the images give \d+ tokens a sample"):
        policy(b)


def test_roll_rows():
    x = torch.arange(12.0).view(2, 6, 1)
    rolled = roll_rows(x, torch.tensor([2, 0]))
    assert rolled[0, :, 0].tolist() == [2, 3, 4, 5, 0, 1] and torch.equal(rolled[1], x[1])
    assert torch.equal(roll_rows(rolled, -torch.tensor([2, 0])), x)


def test_unmasked_causal_forward_equals_the_masked_one(monkeypatch):
    """Left-padded rows run without a mask (rolled so padding comes last) and give the masked forward's
    hidden states at every real token; SDPA then gets no mask and is_causal."""
    policy, proc = tiny_policy("cogact")
    policy.eval()
    embeds, mask, _ = policy.prefix(batch(proc, 4))
    assert (~mask).any() and mask.all(1).any()  # padded rows and a row without padding
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def spy(*args, **kw):
        calls.append((kw.get("attn_mask") is None, kw.get("is_causal", False)))
        return sdpa(*args, **kw)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    with torch.no_grad():
        fast = policy.vlm(embeds, mask)
        assert calls and all(c == (True, True) for c in calls)
        calls.clear()
        masked = policy.vlm(embeds, mask, position_ids=positions(mask))
        assert calls and not any(c[0] for c in calls)
    torch.testing.assert_close(fast[mask], masked[mask], rtol=1e-5, atol=1e-5)


def test_prefix_kv_matches_the_llm_cache():
    policy, proc = tiny_policy("pi0")
    b = batch(proc, n=2)
    embeds, mask, _ = policy.prefix(b)
    cache = new_cache(policy.vlm.llm.config)
    with PrefixKV(policy.vlm.decoder) as kv:
        policy.vlm(embeds, mask, cache=cache)
    for i in range(policy.vlm.llm.config.num_hidden_layers):
        k, v = kv.layer(i, policy.expert.shape.head_dim)
        ck, cv = cache_layer(cache, i)
        torch.testing.assert_close(k, ck)
        torch.testing.assert_close(v, cv)


def test_flow_maths():
    g = torch.Generator().manual_seed(0)
    t = sample_time(20000, torch.device("cpu"), generator=g)
    assert 0.001 <= float(t.min()) and float(t.max()) <= 1.0
    assert abs(float(t.mean()) - (1.5 / 2.5 * 0.999 + 0.001)) < 0.01  # Beta(1.5, 1) has mean 0.6
    a, eps = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    x_t, u = flow_target(a, eps, torch.tensor([1.0, 0.0, 0.5]))
    torch.testing.assert_close(x_t[0], eps[0])
    torch.testing.assert_close(x_t[1], a[1])
    # the exact velocity field of one target integrates back to it, whatever the step count
    out = euler_sample(lambda x, tt: eps - a, eps, steps=10)
    torch.testing.assert_close(out, a, atol=1e-5, rtol=0)


def test_binning_round_trip():
    x = torch.linspace(-1, 1, 1001)
    bins = encode_bins(x, 256)
    assert int(bins.min()) == 0 and int(bins.max()) == 255
    assert float((decode_bins(bins, 256) - x).abs().max()) <= 1 / 256 + 1e-6  # half a bin
    assert encode_bins(torch.tensor([-5.0, 5.0]), 256).tolist() == [0, 255]  # out of range: clipped
