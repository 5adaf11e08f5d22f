"""What every dexvla policy shares: its config base, the model base class, the masked action loss and
the registry.

A policy = a config dataclass (``<Name>Config``, the Exp's ``model`` field) + an ``nn.Module`` built on
:class:`~dexvla.models.vlm.DexboticVLM` + the shared :class:`~dexvla.policies.processor.Processor`.
Models see normalized, dim-padded actions ``[B, T, D]``: ``forward(batch) -> (loss, metrics)`` for
training, ``predict(batch) -> [B, T, D]`` for inference.

Hybrid arms: actions are padded to ``action_dim`` (16: two 7-dim arms + grippers) with a per-sample
``action_dim_mask``; :func:`masked_action_loss` averages only over real dims of real (not padded) steps,
so single-arm and dual-arm episodes train one model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from transformers import PreTrainedTokenizerBase

from ..fields import Config
from ..models.tokenizer import IMAGE_PAD, add_special_tokens, token_id
from ..models.vlm import DexboticVLM, VLMConfig, block_mask

Batch = dict[str, Any]


@dataclass
class PolicyConfig(Config):
    """Fields every policy has. ``horizon`` is the action chunk length T, ``action_dim`` the padded D."""

    vlm: VLMConfig = field(default_factory=VLMConfig)
    horizon: int = 16
    action_dim: int = 16
    freeze: list[str] = field(default_factory=list)  # of: vision, projector, llm, head
    gradient_checkpointing: bool = False

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"model.horizon must be >= 1, got {self.horizon}")
        if self.action_dim < 1:
            raise ValueError(f"model.action_dim must be >= 1, got {self.action_dim}")
        bad = [f for f in self.freeze if f not in PARAM_GROUPS]
        if bad:
            raise ValueError(f"model.freeze: {bad} not among {PARAM_GROUPS}")


PARAM_GROUPS = ("vision", "projector", "llm", "head")


def loss_weights(batch: Batch, shape: tuple[int, int, int], device: torch.device,
                 dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[B, T, D] weights of the action loss: 1 on real dims (``action_dim_mask`` [B, D], from the PadDims stage) of
    real steps (not ``action_is_pad`` [B, T], from the Chunk stage). A batch without either mask is refused: a
    loss over padding would train silently on it."""
    for key, stage in (("action_dim_mask", "PadDims"), ("action_is_pad", "Chunk")):
        if key not in batch:
            raise KeyError(f"the training batch lacks {key!r} (the {stage} stage of the data pipeline adds it): "
                           "the loss would count padded targets")
    b, t, d = shape
    w = batch["action_dim_mask"].to(device, dtype)[:, None, :].expand(b, t, d)
    return w * (~batch["action_is_pad"].to(device, torch.bool)).to(dtype)[:, :, None]


def masked_action_loss(err: torch.Tensor, batch: Batch) -> torch.Tensor:
    """Mean of ``err`` [B, T, D] under :func:`loss_weights` (real dims of real steps)."""
    w = loss_weights(batch, tuple(err.shape), err.device, err.dtype)
    return (err * w).sum() / w.sum().clamp(min=1.0)


def batch_loss_weight(batch: Batch, horizon: int, action_dim: int) -> float:
    """The total weight :func:`masked_action_loss` divides by for this batch (how many real targets)."""
    n = batch["input_ids"].shape[0]
    return float(loss_weights(batch, (n, horizon, action_dim), torch.device("cpu")).sum().clamp(min=1.0))


class VLAPolicy(nn.Module):
    """Base class. Subclasses set ``name`` and ``config_class``, build their head in ``__init__`` and
    implement ``forward`` and ``predict``."""

    name: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig

    def __init__(self, cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.vlm = DexboticVLM(cfg.vlm, len(tokenizer), token_id(tokenizer, IMAGE_PAD), arch=arch)
        if cfg.gradient_checkpointing:
            self.vlm.enable_gradient_checkpointing()

    @classmethod
    def prepare_tokenizer(cls, tokenizer: PreTrainedTokenizerBase, cfg: PolicyConfig) -> PreTrainedTokenizerBase:
        """Add the special tokens this policy needs (before building the model)."""
        return add_special_tokens(tokenizer)

    # ---- what subclasses implement
    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized, padded actions [B, T, D]. Sampling policies draw their starting noise from
        ``generator`` or take it as ``noise`` [B, T, D]; deterministic ones ignore both."""
        raise NotImplementedError

    def head_modules(self) -> list[nn.Module]:
        """The modules that are not the VLM (the action head)."""
        return [m for n, m in self.named_children() if n != "vlm"]

    def blocks(self) -> list[nn.Module]:
        """The repeated layers, in forward order: the vision tower's, the LLM's, then every block list of the
        head. FSDP shards them one by one; ``trainer.compile`` compiles each of them."""
        out = list(self.vlm.vision.layers) + list(self.vlm.decoder.layers)
        for m in self.head_modules():
            for sub in m.modules():
                if isinstance(sub, nn.ModuleList):
                    out.extend(sub)
        return out

    stateful: ClassVar[bool] = False  # carries state from step to step of an episode

    def reset(self) -> None:
        """A new episode starts (stateless policies do nothing)."""

    def session_state(self) -> Any:
        """The episode state a server parks while it runs another client's episode (stateless: None)."""
        return None

    def load_session_state(self, state: Any) -> None:
        """Resume a parked episode state (``None``: a fresh episode)."""
        self.reset()

    # ---- shared plumbing
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        groups = self.vlm.param_groups()
        groups["head"] = [p for m in self.head_modules() for p in m.parameters()]
        return groups

    uses_lm_head: ClassVar[bool] = False
    static_masks: bool = False  # build causal masks here (no data-dependent branches: CUDA-graph capture)

    def unused_parameters(self) -> list[nn.Parameter]:
        """Parameters no output depends on (an untied LM head the policy never reads); they are frozen so
        no gradient is awaited for them (DDP) and no optimizer state is kept."""
        head = self.vlm.llm.get_output_embeddings()
        if self.uses_lm_head or head.weight is self.vlm.llm.get_input_embeddings().weight:
            return []
        return list(head.parameters())

    def apply_freeze(self) -> None:
        """Freeze the groups named in ``cfg.freeze`` and the unused parameters."""
        groups = self.param_groups()
        for name in self.cfg.freeze:
            for p in groups[name]:
                p.requires_grad_(False)
        for p in self.unused_parameters():
            p.requires_grad_(False)

    def prefix(self, batch: Batch, film: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(embeddings [B, L, H], valid mask [B, L]) of the prompt with its images."""
        ids = batch["input_ids"]
        if ids.device.type == "cpu":  # checked on the host, where it costs no wait for the device
            self.vlm.check_slots(ids, batch["pixels"].shape[1])
        ids = ids.to(self.device)
        mask = batch["attention_mask"].to(self.device)
        return self.vlm.embed(ids, batch["pixels"].to(self.device), film=film), mask

    def encode(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(last hidden states [B, L, H], valid mask) of the causal prompt; row ends = ``<|action|>``."""
        embeds, mask = self.prefix(batch)
        mask_4d = block_mask(mask, torch.ones_like(mask[0], dtype=torch.long)) if self.static_masks else None
        return self.vlm(embeds, mask, mask_4d=mask_4d), mask


POLICIES: dict[str, type[VLAPolicy]] = {}


def register_policy(cls: type[VLAPolicy]) -> type[VLAPolicy]:
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    if cls.name in POLICIES and POLICIES[cls.name] is not cls:
        raise ValueError(f"policy {cls.name!r} is registered twice")
    POLICIES[cls.name] = cls
    return cls


def build_policy(cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None) -> VLAPolicy:
    """The policy for ``cfg`` (its class found by config type), with freezing applied. ``tokenizer`` must
    have been through the class's ``prepare_tokenizer``; ``arch`` rebuilds recorded towers (checkpoints)."""
    policy = policy_for_config(cfg)(cfg, tokenizer, arch=arch)
    policy.apply_freeze()
    return policy


def policy_for_config(cfg: PolicyConfig) -> type[VLAPolicy]:
    policy_class("cogact")  # registers all
    for cls in POLICIES.values():
        if type(cfg) is cls.config_class:
            return cls
    raise KeyError(f"no policy takes a {type(cfg).__name__}")


def policy_class(name: str) -> type[VLAPolicy]:
    from . import cogact, discrete, memvla, oft, pi0  # noqa: F401  (registers them)

    if name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; known: {', '.join(sorted(POLICIES))}")
    return POLICIES[name]


