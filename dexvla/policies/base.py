"""What every dexvla policy shares: its config base, the model base class and the registration decorator
(:mod:`dexvla.policies.registry` looks policies up once every one has registered).

A policy = a config dataclass (``<Name>Config``, the Exp's ``model`` field) + an ``nn.Module`` built on
:class:`~dexvla.models.vlm.DexboticVLM` + the shared :class:`~dexvla.policies.processor.Processor`.
Models see normalized, dim-padded actions ``[B, T, D]``: ``forward(batch) -> (loss, metrics)`` for
training, ``predict(batch) -> [B, T, D]`` for inference.

Hybrid arms: actions are padded to ``action_dim`` (16: two 7-dim arms + grippers) with a per-sample
``action_dim_mask``; the loss (:mod:`dexvla.policies.loss`) averages only over real dims of real steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from transformers import PreTrainedTokenizerBase

from ..config import ConfigError
from ..fields import Config
from ..models.fast import FastConfig
from ..models.readout import SpatialReadout
from ..models.tokenizer import IMAGE_PAD, add_special_tokens, token_id
from ..models.vlm import DexboticVLM, VLMConfig, block_mask
from .loss import Batch


@dataclass
class PolicyConfig(Config):
    """Fields every policy has (the Exp's ``model`` section).

    Args:
        vlm: the vision-language model's towers (dexvla.models.vlm.VLMConfig).
        horizon: actions per predicted chunk, T (>= 1; the control steps one inference covers).
        action_dim: width D actions are padded to, with a per-sample dim mask (>= 1; 16 fits two 7-dim arms + grippers).
        freeze: parameter groups not trained, of: vision, projector, llm, head.
        gradient_checkpointing: recompute the towers' (and pi0's expert's) activations in backward: less memory,
            slower steps.
        readout_views: views a spatial readout reads (dexvla.models.readout), its result added to what the action
            head is conditioned on: the number of views the policy is trained on, or -1 for that number as the
            training data gives it (resolved when training starts, recorded so in the checkpoint); 0: none (the
            policy as published). What a small model trained from scratch needs to act on where things are.
        readout_dim: features the readout keeps of each image token (>= 1).
        readout_query: the readout's per-token features are modulated (FiLM) by the prompt's last hidden state,
            so what it reads can follow the instruction (which of several objects, in what order). Policies
            conditioned on that hidden state only (CogACT, MemoryVLA); needs ``readout_views``.
    """

    vlm: VLMConfig = field(default_factory=VLMConfig)
    horizon: int = 16
    action_dim: int = 16
    freeze: list[str] = field(default_factory=list)
    gradient_checkpointing: bool = False
    readout_views: int = 0
    readout_dim: int = 16
    readout_query: bool = False

    def __post_init__(self) -> None:
        if self.readout_views < AUTO_VIEWS:
            raise ValueError(f"model.readout_views must be >= 0 (0: no readout) or -1 (the training data's views), got "
                             f"{self.readout_views}")
        if self.readout_dim < 1:
            raise ValueError(f"model.readout_dim must be >= 1, got {self.readout_dim}")
        if self.readout_query and not self.readout_views:
            raise ValueError("model.readout_query needs a readout (model.readout_views is 0)")
        if self.horizon < 1:
            raise ValueError(f"model.horizon must be >= 1, got {self.horizon}")
        if self.action_dim < 1:
            raise ValueError(f"model.action_dim must be >= 1, got {self.action_dim}")
        bad = [f for f in self.freeze if f not in PARAM_GROUPS]
        if bad:
            raise ValueError(f"model.freeze: {bad} not among {PARAM_GROUPS}")


PARAM_GROUPS = ("vision", "projector", "llm", "head")
AUTO_VIEWS = -1  # model.readout_views: as many views as the training data gives the model


def resolve_readout_views(cfg: PolicyConfig, views: int) -> None:
    """Before the policy is built for training on data that gives it ``views`` views: ``readout_views`` -1 becomes
    that number; another number than it is refused, naming the field (a readout is built for its views)."""
    if cfg.readout_views == AUTO_VIEWS:
        cfg.readout_views = views
    elif cfg.readout_views and cfg.readout_views != views:
        raise ConfigError(f"model.readout_views is {cfg.readout_views}, the training data gives the model {views} "
                         f"views (set it to {views}, or -1 for the data's views)")


class VLAPolicy(nn.Module):
    """Base class. Subclasses set ``name`` and ``config_class``, build their head in ``__init__`` and
    implement ``forward`` and ``predict``."""

    name: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    readout_queries: ClassVar[bool] = False  # the head reads the prompt's last hidden state (model.readout_query)

    def __init__(self, cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.vlm = DexboticVLM(cfg.vlm, len(tokenizer), token_id(tokenizer, IMAGE_PAD), arch=arch)
        if cfg.gradient_checkpointing:
            self.vlm.enable_gradient_checkpointing()
        if cfg.readout_views == AUTO_VIEWS:
            raise ValueError("model.readout_views is -1 (the training data's views): resolve it before the policy is "
                             "built (dexvla.policies.base.resolve_readout_views; training does)")
        if cfg.readout_query and not self.readout_queries:
            raise ValueError(f"model.readout_query: the {self.name} policy has no prompt query for its readout "
                             f"(cogact and memvla have)")
        if cfg.readout_views:
            self.readout = SpatialReadout(cfg.readout_views * self.vlm.tokens_per_image, self.vlm.vision.hidden_size,
                                          cfg.readout_dim, self.readout_width(),
                                          query_width=self.vlm.hidden_size if cfg.readout_query else 0)

    def readout_width(self) -> int:
        """Width of the spatial readout's result: that of what the head adds it to (the LLM's, unless overridden)."""
        return self.vlm.hidden_size

    @classmethod
    def prepare_tokenizer(cls, tokenizer: PreTrainedTokenizerBase, cfg: PolicyConfig) -> PreTrainedTokenizerBase:
        """Add the special tokens this policy needs (before building the model)."""
        return add_special_tokens(tokenizer)

    @classmethod
    def fast_settings(cls, cfg: PolicyConfig) -> FastConfig | None:
        """The FAST settings when this policy reads FAST action tokens (training fits their vocabulary on the data's
        chunks once per run and saves it with the tokenizer: :mod:`dexvla.models.fast`), else None."""
        return None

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
    inpaints: ClassVar[bool] = False  # predict follows a batch's rtc_target / rtc_weights (real-time chunking)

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

    def prefix(self, batch: Batch, film: torch.Tensor | None = None, detach_readout: bool = False
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(embeddings [B, L, H], valid mask [B, L], spatial readout [B, W]) of the prompt with its images; the readout
        is None when the policy has none (``model.readout_views``), else it reads the same tower features the
        embeddings hold (the tower runs once). ``detach_readout``: the readout's gradient stops at those features (it
        does not train the tower). A readout with a query is read in :meth:`encode`, after the LLM."""
        embeds, mask, features = self.prefix_features(batch, film=film)
        return embeds, mask, self.read(features, detach=detach_readout)

    def prefix_features(self, batch: Batch, film: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(embeddings [B, L, H], valid mask [B, L], the tower's features [B, T, C] for the readout, or None without
        one) of the prompt with its images."""
        ids = batch["input_ids"]
        if ids.device.type == "cpu":  # checked on the host, where it costs no wait for the device
            self.vlm.check_slots(ids, batch["pixels"].shape[1])
        ids = ids.to(self.device)
        mask = batch["attention_mask"].to(self.device)
        pixels = batch["pixels"].to(self.device)
        if not self.cfg.readout_views:
            return self.vlm.embed(ids, pixels, film=film), mask, None
        views = pixels.shape[1]
        if views != self.cfg.readout_views:
            raise ValueError(f"model.readout_views is {self.cfg.readout_views}, the batch holds {views} views")
        features = self.vlm.vision(pixels, film=film)
        return self.vlm.embed(ids, None, film=film, features=features), mask, features

    def read(self, features: torch.Tensor | None, query: torch.Tensor | None = None,
             detach: bool = False) -> torch.Tensor | None:
        """The spatial readout [B, W] of the tower's ``features`` (None when the policy has none); ``query`` [B, H]:
        the prompt's last hidden state, which a readout with a query (``model.readout_query``) needs (the readout
        refuses to run without it) and any other ignores."""
        if features is None:
            return None
        return self.readout(features.detach() if detach else features, query if self.cfg.readout_query else None)

    def encode(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(last hidden states [B, L, H], valid mask, spatial readout or None) of the causal prompt; row ends =
        ``<|action|>``."""
        embeds, mask, features = self.prefix_features(batch)
        mask_4d = block_mask(mask, torch.ones_like(mask[0], dtype=torch.long)) if self.static_masks else None
        hidden = self.vlm(embeds, mask, mask_4d=mask_4d)
        return hidden, mask, self.read(features, query=hidden[:, -1])


def with_readout(x: torch.Tensor, spatial: torch.Tensor | None) -> torch.Tensor:
    """``x`` [B, ..., W] plus the spatial readout [B, W] (from :meth:`VLAPolicy.prefix`) at every position of
    each row; ``x`` itself when there is none."""
    if spatial is None:
        return x
    return x + spatial.view(spatial.shape[0], *([1] * (x.dim() - 2)), -1).to(x.dtype)


POLICIES: dict[str, type[VLAPolicy]] = {}  # name -> class; dexvla.policies.registry imports (registers) all six


def register_policy(cls: type[VLAPolicy]) -> type[VLAPolicy]:
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    if cls.name in POLICIES and POLICIES[cls.name] is not cls:
        raise ValueError(f"policy {cls.name!r} is registered twice")
    POLICIES[cls.name] = cls
    return cls
