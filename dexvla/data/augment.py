"""Image augmentation of training views: random-resized crop and colour jitter, on the processor's uint8 views.

:class:`AugmentViews` is the last stage of a training sample (after the :class:`~dexvla.policies.processor.Processor`,
whose ``pixels`` are uint8 [V, S, S, 3] at the model's image size); ``BaseExp.build_dataset`` adds it when
``augment`` (:class:`~dexvla.config.AugmentConfig`) changes anything. Inference never runs it: a served observation
goes through the pipeline and the processor alone.

Draws come from one generator per process, seeded from the stage's seed and the DataLoader worker's id, so a run's
augmentations follow ``trainer.seed`` (the sampler's order and the worker each batch goes to are fixed by it too);
each view of each sample gets its own crop and jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..config import AugmentConfig

_GREY = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma weights


def _uniform(g: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=g))


def crop_box(size: int, scale: tuple[float, float], ratio: tuple[float, float],
             g: torch.Generator) -> tuple[int, int, int, int]:
    """(top, left, height, width) of a crop of a ``size`` x ``size`` view: area ``scale`` of it, aspect (w / h)
    log-uniform in ``ratio``, clamped to the view, placed uniformly."""
    area = size * size * _uniform(g, *scale)
    r = math.exp(_uniform(g, math.log(ratio[0]), math.log(ratio[1])))
    w = min(size, max(1, round(math.sqrt(area * r))))
    h = min(size, max(1, round(math.sqrt(area / r))))
    top = int(torch.randint(0, size - h + 1, (), generator=g))
    left = int(torch.randint(0, size - w + 1, (), generator=g))
    return top, left, h, w


_GREY_T = torch.tensor(_GREY, dtype=torch.float64)
_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=torch.float64)
_FROM_YIQ = torch.linalg.inv(_TO_YIQ)


def colour_map(gain: float, saturation: float, hue_turn: float) -> torch.Tensor:
    """The 3x3 linear map of RGB: ``gain`` times a saturation blend with the grey (``saturation`` 1: unchanged) and a
    hue rotation by ``hue_turn`` of a circle about the grey axis (in YIQ space); both keep grey pixels grey."""
    sat = saturation * torch.eye(3, dtype=torch.float64) + (1 - saturation) * _GREY_T[None, :].expand(3, 3)
    c, s = math.cos(2 * math.pi * hue_turn), math.sin(2 * math.pi * hue_turn)
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)
    return gain * (_FROM_YIQ @ rot @ _TO_YIQ @ sat)


def augment_view(view: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """One uint8 [S, S, 3] view, cropped and resized back to S x S, then jittered: brightness (scale), contrast (blend
    with the mean grey), saturation (blend with the pixel's grey), hue (rotation), composed as one affine colour map;
    uint8 [S, S, 3] out."""
    size = view.shape[0]
    x = view.permute(2, 0, 1).float()  # [3, S, S]
    if cfg.crops:
        top, left, h, w = crop_box(size, tuple(cfg.crop_scale), tuple(cfg.crop_ratio), g)
        x = F.interpolate(x[None, :, top:top + h, left:left + w], size=(size, size), mode="bilinear",
                          align_corners=False, antialias=h > size or w > size)[0]
    if cfg.brightness > 0 or cfg.contrast > 0 or cfg.saturation > 0 or cfg.hue > 0:
        b = _uniform(g, 1 - cfg.brightness, 1 + cfg.brightness) if cfg.brightness > 0 else 1.0
        c = _uniform(g, 1 - cfg.contrast, 1 + cfg.contrast) if cfg.contrast > 0 else 1.0
        s = _uniform(g, 1 - cfg.saturation, 1 + cfg.saturation) if cfg.saturation > 0 else 1.0
        h = _uniform(g, -cfg.hue, cfg.hue) if cfg.hue > 0 else 0.0
        flat = x.reshape(3, -1)
        grey_mean = b * float(_GREY_T.float() @ flat.mean(1))  # the brightened view's mean grey
        x = (colour_map(b * c, s, h).float() @ flat + (1 - c) * grey_mean).reshape(3, size, size)
    return x.clamp_(0.0, 255.0).round_().to(torch.uint8).permute(1, 2, 0).contiguous()


@dataclass
class AugmentViews:
    """Training-only stage: every view of ``pixels`` (uint8 [V, S, S, 3]) augmented as ``cfg`` says.

    ``seed`` (the run's ``trainer.seed``) and the DataLoader worker's id seed the process's generator, made on the
    first sample each process augments."""

    cfg: AugmentConfig
    seed: int = 0
    _gen: torch.Generator | None = field(default=None, init=False, repr=False, compare=False)

    def generator(self) -> torch.Generator:
        if self._gen is None:
            worker = torch.utils.data.get_worker_info()
            wid = worker.id if worker is not None else -1
            g = torch.Generator()
            g.manual_seed(int(np.random.SeedSequence([self.seed, wid + 1]).generate_state(1, np.uint64)[0] >> 1))
            self._gen = g
        return self._gen

    def __getstate__(self) -> dict[str, Any]:
        return {"cfg": self.cfg, "seed": self.seed, "_gen": None}  # each worker process draws its own stream

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        pixels = sample.get("pixels")
        if pixels is None:
            raise KeyError("AugmentViews runs after the processor: the sample has no 'pixels'")
        g = self.generator()
        out = dict(sample)
        out["pixels"] = torch.stack([augment_view(v, self.cfg, g) for v in pixels])
        return out

    def inverse(self, sample: dict[str, Any]) -> dict[str, Any]:
        return sample
