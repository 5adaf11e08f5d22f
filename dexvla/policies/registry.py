"""Every policy, by name and by config type: importing this module imports the six policy modules, each of
which registers its class (:func:`dexvla.policies.base.register_policy`), so a lookup here always sees them all."""

from __future__ import annotations

from transformers import PreTrainedTokenizerBase

from . import cogact, discrete, memvla, oft, pi0, pi05  # noqa: F401  (each registers its policy)
from .base import POLICIES, PolicyConfig, VLAPolicy


def policy_class(name: str) -> type[VLAPolicy]:
    """The policy registered as ``name``; KeyError naming the known ones otherwise."""
    if name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; known: {', '.join(sorted(POLICIES))}")
    return POLICIES[name]


def policy_for_config(cfg: PolicyConfig) -> type[VLAPolicy]:
    """The policy whose config class ``cfg`` is (exactly: a subclass config is another policy's)."""
    for cls in POLICIES.values():
        if type(cfg) is cls.config_class:
            return cls
    raise KeyError(f"no policy takes a {type(cfg).__name__}")


def build_policy(cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None) -> VLAPolicy:
    """The policy for ``cfg`` (its class found by config type), with freezing applied. ``tokenizer`` must
    have been through the class's ``prepare_tokenizer``; ``arch`` rebuilds recorded towers (checkpoints)."""
    policy = policy_for_config(cfg)(cfg, tokenizer, arch=arch)
    policy.apply_freeze()
    return policy
