"""Tiny policies and batches for the policy tests: real models from tiny presets, a trained tiny tokenizer."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

from dexvla.models.fast import FastTokenizer, attach, real_chunk
from dexvla.models.tokenizer import train_tiny_tokenizer
from dexvla.models.vlm import VLMConfig
from dexvla.policies.base import PolicyConfig, VLAPolicy
from dexvla.policies.registry import build_policy, policy_class
from dexvla.policies.processor import Processor

PROMPTS = ["pick up the red cube", "stack the green cube on the blue cube", "press the buttons in order"]
IMAGE = 32
TINY_HEADS = {"cogact": {"dit_size": "tiny"}, "memvla": {"dit_size": "tiny", "group_size": 2, "per_tokens": 2}}


@functools.lru_cache(maxsize=1)
def _base_tokenizer():
    return train_tiny_tokenizer(PROMPTS, vocab_size=400)


def tiny_policy(name: str, seed: int = 0, **overrides: Any) -> tuple[VLAPolicy, Processor]:
    cls = policy_class(name)
    kw = {"vlm": VLMConfig(image_size=IMAGE), "horizon": 4, **TINY_HEADS.get(name, {}), **overrides}
    cfg: PolicyConfig = cls.config_class(**kw)
    tok = cls.prepare_tokenizer(_fresh_tokenizer(), cfg)
    fast = cls.fast_settings(cfg)
    if fast is not None:  # fitted on chunks like the ones batch() gives, as training fits it on the dataset's
        attach(tok, FastTokenizer.fit(fast_chunks(cfg.horizon), fast))
    torch.manual_seed(seed)
    policy = build_policy(cfg, tok)
    proc = Processor(tok, ["main", "wrist"], policy.vlm.tokens_per_image, IMAGE)
    return policy, proc


def _fresh_tokenizer():
    import copy

    return copy.deepcopy(_base_tokenizer())


def samples(n: int, seed: int = 0, dims: int = 7, horizon: int = 4, action_dim: int = 16) -> list[dict[str, Any]]:
    """Random samples as the data pipeline leaves them: normalized, padded to ``action_dim``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        real = np.arange(action_dim) < dims
        out.append({
            "images": {k: rng.integers(0, 256, (IMAGE + 8 * (k == "wrist"), IMAGE, 3), dtype=np.uint8)
                       for k in ("main", "wrist")},
            "prompt": PROMPTS[i % len(PROMPTS)],
            "state": np.where(real, rng.uniform(-1, 1, action_dim), 0).astype(np.float32),
            "actions": np.where(real, rng.uniform(-1, 1, (horizon, action_dim)), 0).astype(np.float32),
            "action_is_pad": np.arange(horizon) >= horizon - (i % 2),
            "action_dim_mask": real,
            "state_dim_mask": real,
            "episode": i // 2, "frame": i % 2,
        })
    return out


def fast_chunks(horizon: int, n: int = 64) -> list[np.ndarray]:
    """What FAST encodes of the chunks of samples(n): their real dims, padded steps holding the last real one."""
    return [real_chunk(s["actions"], s["action_dim_mask"], s["action_is_pad"])
            for seed in range(n // 4) for s in samples(4, seed, horizon=horizon)]


def batch(proc: Processor, n: int = 4, seed: int = 0, **kw: Any) -> dict[str, Any]:
    return proc.collate([proc(s) for s in samples(n, seed, **kw)])
