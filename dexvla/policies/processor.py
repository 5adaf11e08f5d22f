"""The processor: samples (after the data transforms) -> model inputs, the same for training and inference.

Per sample (in DataLoader workers, or once per observation at inference) it stacks the views named by
``image_keys`` into uint8 [V, S, S, 3] and tokenizes ``template.format(prompt=...)`` with ``<image>``
expanded into ``V * N`` image slots and the ``<|action|>`` query at the end. :meth:`Processor.collate`
left-pads the ids into a batch. Normalization and action transforms stay in
:mod:`dexvla.data.transforms`; the model gets already-normalized state and actions.
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from transformers import PreTrainedTokenizerBase

from ..config import DEFAULT_TEMPLATE
from ..data.transforms import TENSOR_KEYS
from ..models.tokenizer import ACTION_QUERY, IMAGE_PAD, IMAGE_TOKEN, token_id

log = logging.getLogger(__name__)


def resize_uint8(image: np.ndarray | torch.Tensor, size: int) -> np.ndarray | torch.Tensor:
    """Resize an HxWx3 uint8 image (numpy, or a torch tensor on any device: resized there) to size x size (bilinear,
    antialiased); returns it unchanged if it fits."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    on_device = isinstance(image, torch.Tensor)
    x = image if on_device else torch.from_numpy(np.require(image, requirements=("C", "W")))  # (a copy if read-only)
    x = x.permute(2, 0, 1)[None].float()
    y = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    y = y[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8)
    return y if on_device else y.numpy()


class Processor:
    def __init__(self, tokenizer: PreTrainedTokenizerBase, image_keys: Sequence[str], tokens_per_image: int,
                 image_size: int, template: str = DEFAULT_TEMPLATE, max_prompt_tokens: int = 64):
        if template.count(IMAGE_TOKEN) != 1 or "{prompt}" not in template:
            raise ValueError(f"prompt template must hold one {IMAGE_TOKEN} and a {{prompt}} field: {template!r}")
        if not image_keys:
            raise ValueError("the processor needs at least one camera (image_keys)")
        self.tokenizer = tokenizer
        self.image_keys = list(image_keys)
        self.tokens_per_image = tokens_per_image
        self.image_size = image_size
        self.template = template
        self.max_prompt_tokens = max_prompt_tokens
        self.pad_id = int(tokenizer.pad_token_id)
        self.image_pad_id = token_id(tokenizer, IMAGE_PAD)
        self.query_id = token_id(tokenizer, ACTION_QUERY)
        self._warned = False

    @property
    def image_tokens(self) -> int:
        return self.tokens_per_image * len(self.image_keys)

    @property
    def max_length(self) -> int:
        """The longest sequence :meth:`tokenize` can give (what fixed-layout batches pad to)."""
        before = self.template.split(IMAGE_TOKEN)[0]
        pre = len(self.tokenizer(before, add_special_tokens=False)["input_ids"]) if before else 0
        return max(pre, self.max_prompt_tokens) + self.image_tokens + 1

    def tokenize(self, prompt: str) -> list[int]:
        before, after = self.template.format(prompt=prompt).split(IMAGE_TOKEN)
        pre = self.tokenizer(before, add_special_tokens=False)["input_ids"] if before else []
        post = self.tokenizer(after, add_special_tokens=False)["input_ids"] if after else []
        room = self.max_prompt_tokens - len(pre)
        if len(post) > room:
            if not self._warned:
                log.warning("prompt longer than %d tokens, truncated: %r", self.max_prompt_tokens, prompt)
                self._warned = True
            post = post[:max(room, 0)]
        return pre + [self.image_pad_id] * self.image_tokens + post + [self.query_id]

    def images(self, images: dict[str, Any]) -> np.ndarray | torch.Tensor:
        """The views of ``image_keys`` stacked, uint8 [V, S, S, 3]: a numpy array, or where the views are torch tensors
        (an evaluator's device cameras) a tensor on their device, made there."""
        missing = [k for k in self.image_keys if k not in images]
        if missing:
            raise KeyError(f"the sample has no image {missing[0]!r} (has {sorted(images)}; the model reads "
                           f"{self.image_keys})")
        on_device = [images[k] for k in self.image_keys if isinstance(images[k], torch.Tensor)]
        views = []
        for k in self.image_keys:
            img = images[k]
            if on_device and not isinstance(img, torch.Tensor):
                img = torch.as_tensor(np.asarray(img), device=on_device[0].device)
            elif not on_device:
                img = np.asarray(img)
            if img.dtype not in (np.uint8, torch.uint8) or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"image {k!r} must be uint8 HxWx3, got {img.dtype} {tuple(img.shape)}")
            views.append(resize_uint8(img, self.image_size))
        return torch.stack(views) if on_device else np.stack(views)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        """Add ``input_ids`` and the stacked ``pixels``; the rest of the sample passes through."""
        out = dict(sample)
        pixels = self.images(sample["images"])
        out["pixels"] = pixels if isinstance(pixels, torch.Tensor) else torch.from_numpy(pixels)
        out["input_ids"] = torch.tensor(self.tokenize(str(sample.get("prompt", ""))), dtype=torch.long)
        del out["images"]
        return out

    def inverse(self, sample: dict[str, Any]) -> dict[str, Any]:
        return sample

    def collate(self, samples: list[dict[str, Any]], pad_to: int | None = None) -> dict[str, Any]:
        """A batch: left-padded ``input_ids`` + ``attention_mask`` (to the longest sample, or ``pad_to``),
        stacked ``pixels`` and tensors."""
        n = max([len(s["input_ids"]) for s in samples] + [pad_to or 0])
        ids = torch.full((len(samples), n), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(samples), n), dtype=torch.bool)
        for i, s in enumerate(samples):
            k = len(s["input_ids"])
            ids[i, n - k:] = s["input_ids"]
            mask[i, n - k:] = True
        batch: dict[str, Any] = {"input_ids": ids, "attention_mask": mask,
                                 "pixels": torch.stack([s["pixels"] for s in samples])}
        for key in TENSOR_KEYS + ("episode", "frame"):
            if key in samples[0]:
                batch[key] = torch.stack([torch.as_tensor(s[key]) for s in samples])
        if "prompt" in samples[0]:
            batch["prompt"] = [s["prompt"] for s in samples]
        return batch
