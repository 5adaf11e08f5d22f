"""DexboticVLM: vision tower + projector + causal LLM, with image tokens spliced into the prompt.

The processor expands each prompt's ``<image>`` into ``V * N`` ``IMAGE_PAD`` ids (V views, N patches
a view); :meth:`DexboticVLM.embed` scatters the projected image features into those slots, so one
batched LLM forward covers every sample. Sequences are left-padded: the last position of every row
is its final prompt token (the ``<|action|>`` query), whatever the prompt's length. Position ids
count valid tokens only.

Attention is causal by default; policies pass a block mask from :func:`block_mask` for prefix-LM
(pi0) and parallel-decoding (OFT) layouts.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from transformers import DynamicCache, PreTrainedModel

from ..fields import Config
from .presets import architecture, build_llm, llm_from_arch
from .projector import build_projector
from .vision import VisionTower


@dataclass
class VLMConfig(Config):
    """Which towers make the VLM.

    Args:
        llm: an LLM preset (qwen2-tiny, qwen3-tiny, qwen2.5-0.5b, qwen2.5-1.5b, qwen3-0.6b; random init) or a local
            HF folder (its safetensors weights).
        vision: a vision preset (siglip-tiny, clip-tiny, siglip-base, clip-base, clip-large) or a local HF folder.
        projector: vision features to LLM width: linear | mlp<N>x_gelu (N layers with GELU between; mlp2x_gelu).
        image_size: pixels per side of every view the model sees (views of other sizes are resized).
        attn_implementation: the LLM's attention kernel, as transformers names it (sdpa, eager, ...).
    """

    llm: str = "qwen2-tiny"
    vision: str = "siglip-tiny"
    projector: str = "mlp2x_gelu"
    image_size: int = 224
    attn_implementation: str = "sdpa"


def positions(attention_mask: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
    """Position ids counting valid tokens only (left padding gets position 0), offset by ``start`` [B]."""
    pos = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
    return pos if start is None else pos + start[:, None]


def block_mask(valid: torch.Tensor, new_block: torch.Tensor) -> torch.Tensor:
    """A [B, 1, L, L] boolean attention mask (True = may attend) for block-causal layouts.

    ``valid`` [B, L] marks real tokens; ``new_block`` [L] or [B, L] is 1 where a token starts a new
    block. Token i sees token j when j's block is not after i's: all ones = causal, a zero run = a
    bidirectional block (pi0's prefix, OFT's action slots). Every token sees itself, so padded rows
    never softmax over nothing."""
    blocks = torch.broadcast_to(new_block, valid.shape).long().cumsum(-1)
    mask = (blocks[:, None, :] <= blocks[:, :, None]) & valid[:, None, :] & valid[:, :, None]
    eye = torch.eye(valid.shape[1], dtype=torch.bool, device=valid.device)
    return (mask | eye)[:, None]


def roll_rows(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Row b of ``x`` [B, L, ...] rotated left by ``shift[b]`` positions (negative: right)."""
    n = x.shape[1]
    idx = (torch.arange(n, device=x.device)[None] + shift[:, None]) % n
    return x.gather(1, idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(x.shape))


def cache_kwarg(model: nn.Module) -> str:
    """The name under which this transformers version's decoder takes a KV cache."""
    params = inspect.signature(model.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


def new_cache(config: Any) -> DynamicCache:
    try:
        return DynamicCache(config=config)
    except TypeError:  # older transformers
        return DynamicCache()


def cache_layer(cache: DynamicCache, i: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(keys, values) [B, kv_heads, L, head_dim] of layer i, after RoPE."""
    layer = cache.layers[i]
    return layer.keys, layer.values


class DexboticVLM(nn.Module):
    def __init__(self, cfg: VLMConfig, vocab_size: int, image_pad_id: int, arch: dict | None = None):
        """``arch`` (from :meth:`architecture`): rebuild the towers from recorded configs instead of the
        presets / folders named in ``cfg`` (loading a checkpoint; its weights are loaded after)."""
        super().__init__()
        self.cfg = cfg
        self.vision = VisionTower(cfg.vision, cfg.image_size, arch=arch["vision"] if arch else None)
        if arch:
            self.llm: PreTrainedModel = llm_from_arch(arch["llm"], cfg.attn_implementation)
        else:
            self.llm = build_llm(cfg.llm, vocab_size, cfg.attn_implementation)
        self.projector = build_projector(cfg.projector, self.vision.hidden_size, self.hidden_size)
        self.image_pad_id = image_pad_id
        self._cache_kw = cache_kwarg(self.llm.model)

    @property
    def hidden_size(self) -> int:
        return self.llm.config.hidden_size

    def architecture(self) -> dict:
        """The towers' configs, enough to rebuild this VLM without the folders it came from."""
        return {"llm": architecture(self.llm), "vision": architecture(self.vision.model)}

    @property
    def tokens_per_image(self) -> int:
        return self.vision.tokens_per_image

    @property
    def decoder(self) -> nn.Module:
        """The LLM without its LM head (hidden states out)."""
        return self.llm.model

    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.llm.get_input_embeddings()(input_ids)

    def embed(self, input_ids: torch.Tensor, images: torch.Tensor | None, film: torch.Tensor | None = None,
              features: torch.Tensor | None = None) -> torch.Tensor:
        """Token embeddings [B, L, H] with image features in the IMAGE_PAD slots.

        ``images`` uint8 [B, V, H, W, 3]; each row must hold exactly V * N IMAGE_PAD ids (:meth:`check_slots`).
        ``features``: the vision tower's output [B, V * N, C] when the caller computed it (``images`` then unused,
        may be None)."""
        embeds = self.embed_tokens(input_ids)
        if features is None:
            if images is None:
                raise ValueError("embed needs the images or the vision tower's features of them")
            features = self.vision(images, film=film)
        feats = self.projector(features).to(embeds.dtype)
        return embeds.masked_scatter((input_ids == self.image_pad_id)[..., None], feats)

    def check_slots(self, input_ids: torch.Tensor, views: int) -> None:
        """Raise unless every row of ``input_ids`` holds one IMAGE_PAD slot per image token of ``views`` views.
        Callers run it on the host copy of a batch, before it moves to the device (on an accelerator the check
        would wait for it)."""
        per_row = (input_ids == self.image_pad_id).sum(-1)
        expected = views * self.tokens_per_image
        if not bool((per_row == expected).all()):
            raise ValueError(f"prompts hold {per_row.tolist()} image slots, the images give {expected} "
                             f"tokens a sample (views x {self.tokens_per_image})")

    def forward(self, embeds: torch.Tensor, attention_mask: torch.Tensor, position_ids: torch.Tensor | None = None,
                mask_4d: torch.Tensor | None = None, cache: DynamicCache | None = None) -> torch.Tensor:
        """Last hidden states [B, L, H]. ``mask_4d`` (see :func:`block_mask`) replaces the causal mask;
        ``cache`` (a DynamicCache) is filled with every layer's keys and values."""
        if position_ids is None and mask_4d is None and cache is None:
            return self._causal(embeds, attention_mask)
        if position_ids is None:
            position_ids = positions(attention_mask)
        kw: dict[str, Any] = {"inputs_embeds": embeds, "position_ids": position_ids,
                              "attention_mask": mask_4d if mask_4d is not None else attention_mask,
                              "use_cache": cache is not None}
        if cache is not None:
            kw[self._cache_kw] = cache
        return self.decoder(**kw).last_hidden_state

    def _causal(self, embeds: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        """The plain causal forward of left-padded rows, without a mask: each row is rolled so that its
        padding comes last (a causal token never sees what follows it), the decoder runs with positions
        0, 1, 2, ... and no attention mask (SDPA's causal kernel, much faster than a masked one), and the
        hidden states are rolled back. Real tokens get the same positions and context as with the mask."""
        pads = (~attention_mask.bool()).sum(-1)
        n = embeds.shape[1]
        position_ids = torch.arange(n, device=embeds.device)[None].expand(embeds.shape[0], -1)
        hidden = self.decoder(inputs_embeds=roll_rows(embeds, pads), position_ids=position_ids,
                              attention_mask=None, use_cache=False).last_hidden_state
        return roll_rows(hidden, -pads)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.llm.get_output_embeddings()(hidden)

    def decode_step(self, embeds: torch.Tensor, attention_mask: torch.Tensor, position_ids: torch.Tensor,
                    cache: DynamicCache) -> torch.Tensor:
        """One incremental step: ``embeds`` [B, 1, H] appended after what ``cache`` holds; the mask
        covers the cached tokens and the new one. Returns the new token's hidden state [B, 1, H]."""
        out = self.decoder(inputs_embeds=embeds, attention_mask=attention_mask, position_ids=position_ids,
                           use_cache=True, **{self._cache_kw: cache})
        return out.last_hidden_state

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        return {"vision": list(self.vision.parameters()), "projector": list(self.projector.parameters()),
                "llm": list(self.llm.parameters())}

    def enable_gradient_checkpointing(self) -> None:
        self.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        self.vision.model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
