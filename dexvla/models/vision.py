"""The vision encoder: uint8 camera images in, one row of patch features per view out.

Views share the tower: ``[B, V, H, W, 3]`` uint8 becomes ``[B, V * N, C]`` (N patches per view, in view
order). Pixels are resized to the tower's size and normalized with the tower's own mean/std on the
model's device, so the data pipeline moves uint8 only. SigLIP gives its last hidden state; CLIP the
penultimate layer without the class token (the features LLaVA-style VLMs read; the tower is cut
there, so no parameter goes unused).

FiLM (OpenVLA-OFT): ``film`` [B, 2, C] (gamma, beta) scales and shifts every encoder layer's output,
``x = (1 + gamma) * x + beta``, so the language instruction steers what the tower attends to.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .presets import IMAGE_MEAN_STD, build_vision, vision_from_arch


def _encoder_layers(model: nn.Module) -> nn.ModuleList:
    for name, module in model.named_modules():
        if name.endswith("encoder.layers") and isinstance(module, nn.ModuleList):
            return module
    raise ValueError(f"{type(model).__name__}: no encoder layers found")


def _drop_unused(model: nn.Module, family: str, layers: nn.ModuleList) -> None:
    """Remove what the features never pass through, so no parameter goes without a gradient: SigLIP's
    pooling head; CLIP's last layer and post-layernorm (the features are the penultimate layer's)."""
    for module in model.modules():
        if family == "siglip" and getattr(module, "use_head", False):
            module.use_head = False
            module.head = None
        if family == "clip" and isinstance(getattr(module, "post_layernorm", None), nn.LayerNorm):
            module.post_layernorm = nn.Identity()
    if family == "clip":
        del layers[len(layers) - 1]


class VisionTower(nn.Module):
    def __init__(self, name: str, image_size: int, arch: dict | None = None):
        super().__init__()
        self.model, self.family = vision_from_arch(arch) if arch else build_vision(name, image_size)
        self.image_size = image_size
        mean, std = IMAGE_MEAN_STD[self.family]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1) * 255.0, persistent=False)
        self._film: torch.Tensor | None = None
        self.layers = _encoder_layers(self.model)
        _drop_unused(self.model, self.family, self.layers)
        for layer in self.layers:
            layer.register_forward_hook(self._apply_film)

    @property
    def hidden_size(self) -> int:
        return self.model.config.hidden_size

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.model.config.patch_size) ** 2

    def _apply_film(self, module: nn.Module, args: tuple,
                    output: torch.Tensor | tuple) -> torch.Tensor | tuple | None:
        if self._film is None:
            return None
        hidden = output[0] if isinstance(output, tuple) else output
        gamma, beta = self._film[:, 0:1], self._film[:, 1:2]
        hidden = (1 + gamma.to(hidden.dtype)) * hidden + beta.to(hidden.dtype)
        return (hidden,) + tuple(output[1:]) if isinstance(output, tuple) else hidden

    def pixels(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [N, H, W, 3] -> normalized float [N, 3, S, S] in the tower's dtype."""
        x = images.permute(0, 3, 1, 2).float()
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True,
                              align_corners=False)
        x = (x - self.mean) / self.std
        return x.to(next(self.model.parameters()).dtype)

    def forward(self, images: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """images uint8 [B, V, H, W, 3] -> features [B, V * N, C]; ``film`` [B, 2, C] or None."""
        b, v = images.shape[:2]
        x = self.pixels(images.reshape(b * v, *images.shape[2:]))
        self._film = None if film is None else film.repeat_interleave(v, dim=0)
        try:
            feats = self.model(pixel_values=x).last_hidden_state
            if self.family == "clip":
                feats = feats[:, 1:]  # drop the class token
        finally:
            self._film = None
        return feats.reshape(b, v * feats.shape[1], feats.shape[2])
