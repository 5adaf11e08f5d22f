"""OpenVLA-OFT: the whole chunk in one forward pass, regressed with an L1 loss.

After the prompt come an optional proprio token (the normalized state through a 2-layer MLP) and one
learned action slot per chunk step; those tokens form one bidirectional block that sees the whole
prompt, so every step is decoded in parallel. An MLP-ResNet maps each slot's last hidden state to
that step's action. With ``use_film`` the mean embedding of the prompt's text tokens scales and shifts
every vision-encoder layer (FiLM, zero-initialized so training starts from the plain tower). With
``readout_views`` (dexvla.policies.base) a spatial readout of every image token (dexvla.models.readout) is
added to each slot's hidden state before the head, so the head can read where things are without the LLM's
attention first learning where to look (what a small model trained from scratch needs; see the Exp in
examples/).

(OFT proper uses one slot per action dim; one slot per step keeps the sequence 16x shorter with
16 padded dims, and the head still sees each step's full hidden state.)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedTokenizerBase

from ..models.mlp_resnet import MLPResNet
from ..models.vlm import block_mask
from .base import PolicyConfig, VLAPolicy, register_policy, with_readout
from .loss import Batch, masked_action_loss


@dataclass
class OFTConfig(PolicyConfig):
    """OpenVLA-OFT's head: one learned slot per chunk step, decoded in parallel, regressed by an MLP-ResNet.

    Args:
        head_hidden: width of the MLP-ResNet head (0: the LLM's width).
        head_blocks: residual blocks of the head.
        use_proprio: feed the normalized state as one token after the prompt.
        use_film: condition every vision layer on the prompt's mean text embedding (FiLM, zero-initialized).
    """

    horizon: int = 8
    head_hidden: int = 0
    head_blocks: int = 2
    use_proprio: bool = True
    use_film: bool = False


@register_policy
class OFTPolicy(VLAPolicy):
    name = "oft"
    config_class = OFTConfig

    def __init__(self, cfg: OFTConfig, tokenizer: PreTrainedTokenizerBase, arch: dict | None = None):
        super().__init__(cfg, tokenizer, arch)
        h = self.vlm.hidden_size
        self.slots = nn.Parameter(torch.randn(cfg.horizon, h) * 0.02)
        self.head = MLPResNet(h, cfg.head_hidden or h, cfg.action_dim, cfg.head_blocks)
        if cfg.use_proprio:
            self.proprio = nn.Sequential(nn.Linear(cfg.action_dim, h), nn.GELU(), nn.Linear(h, h))
        if cfg.use_film:
            self.film = nn.Linear(h, 2 * self.vlm.vision.hidden_size)
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        groups = super().param_groups()
        groups["head"].append(self.slots)
        return groups

    def _film(self, batch: Batch) -> torch.Tensor | None:
        if not self.cfg.use_film:
            return None
        ids = batch["input_ids"].to(self.device)
        text = batch["attention_mask"].to(self.device) & (ids != self.vlm.image_pad_id)
        emb = self.vlm.embed_tokens(ids)
        lang = (emb * text[..., None]).sum(1) / text.sum(1, keepdim=True).clamp(min=1)
        return self.film(lang).view(ids.shape[0], 2, -1)

    def _actions(self, batch: Batch) -> torch.Tensor:
        film = self._film(batch)
        embeds, mask, spatial = self.prefix(batch, film=film)
        b, p = mask.shape
        extra = [self.slots[None].expand(b, -1, -1).to(embeds.dtype)]
        if self.cfg.use_proprio:
            if "state" not in batch:
                raise KeyError("OFT with use_proprio needs the batch's 'state'")
            extra.insert(0, self.proprio(batch["state"].to(self.device, embeds.dtype))[:, None])
        extra_t = torch.cat(extra, dim=1)
        n = extra_t.shape[1]
        valid = torch.cat([mask, torch.ones((b, n), dtype=torch.bool, device=self.device)], dim=1)
        new_block = torch.ones(p + n, dtype=torch.long, device=self.device)
        new_block[p + 1:] = 0  # the extra tokens: one bidirectional block after the causal prompt
        hidden = self.vlm(torch.cat([embeds, extra_t], dim=1), valid, mask_4d=block_mask(valid, new_block))
        slots = hidden[:, -self.cfg.horizon:]
        return self.head(with_readout(slots, spatial)).float()

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        pred = self._actions(batch)
        target = batch["actions"].to(self.device).float()
        return masked_action_loss(F.l1_loss(pred, target, reduction="none"), batch), {}

    @torch.no_grad()
    def predict(self, batch: Batch, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        return self._actions(batch)
