"""Named model configs for the LLMs and vision towers, and the one place that turns a name or a
local folder into a ``transformers`` module.

A model field names either a preset below (a random init from that config: what tests, CPU demos and
throughput benchmarks use) or a local HF folder (``from_pretrained``: what users with real weights do).
Nothing is downloaded, nothing of a folder is executed or unpickled: a folder whose JSON names custom
code (``auto_map``) is refused, and so is one without safetensors weights (``pytorch_model.bin`` is
never opened); ``transformers`` is always called with ``trust_remote_code=False``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from transformers import (AutoConfig, AutoModelForCausalLM, CLIPVisionConfig, CLIPVisionModel, PretrainedConfig,
                          PreTrainedModel, Qwen2Config, Qwen3Config, SiglipVisionConfig, SiglipVisionModel)

from ..checkpoint_files import CUSTOM_CODE_KEY, CheckpointError, read_json_file, refuse_custom_code

LLM_PRESETS: dict[str, dict[str, Any]] = {
    # CPU-sized: trains in minutes on two cores
    "qwen2-tiny": dict(family="qwen2", hidden_size=128, intermediate_size=384, num_hidden_layers=4,
                       num_attention_heads=4, num_key_value_heads=2, tie_word_embeddings=True),
    "qwen3-tiny": dict(family="qwen3", hidden_size=128, intermediate_size=384, num_hidden_layers=4,
                       num_attention_heads=4, num_key_value_heads=2, head_dim=32, tie_word_embeddings=True),
    # the published shapes (random init here; load real weights from a folder)
    "qwen2.5-0.5b": dict(family="qwen2", hidden_size=896, intermediate_size=4864, num_hidden_layers=24,
                         num_attention_heads=14, num_key_value_heads=2, tie_word_embeddings=True,
                         rope_theta=1_000_000.0, vocab_size=151_936),
    "qwen2.5-1.5b": dict(family="qwen2", hidden_size=1536, intermediate_size=8960, num_hidden_layers=28,
                         num_attention_heads=12, num_key_value_heads=2, tie_word_embeddings=True,
                         rope_theta=1_000_000.0, vocab_size=151_936),
    "qwen3-0.6b": dict(family="qwen3", hidden_size=1024, intermediate_size=3072, num_hidden_layers=28,
                       num_attention_heads=16, num_key_value_heads=8, head_dim=128, tie_word_embeddings=True,
                       rope_theta=1_000_000.0, vocab_size=151_936),
}

VISION_PRESETS: dict[str, dict[str, Any]] = {
    "siglip-tiny": dict(family="siglip", hidden_size=128, intermediate_size=384, num_hidden_layers=2,
                        num_attention_heads=4, patch_size=16),
    "clip-tiny": dict(family="clip", hidden_size=128, intermediate_size=384, num_hidden_layers=2,
                      num_attention_heads=4, patch_size=16),
    "siglip-base": dict(family="siglip", hidden_size=768, intermediate_size=3072, num_hidden_layers=12,
                        num_attention_heads=12, patch_size=16),
    "clip-base": dict(family="clip", hidden_size=768, intermediate_size=3072, num_hidden_layers=12,
                      num_attention_heads=12, patch_size=16),
    "clip-large": dict(family="clip", hidden_size=1024, intermediate_size=4096, num_hidden_layers=24,
                       num_attention_heads=16, patch_size=14),
}

_LLM_CONFIGS = {"qwen2": Qwen2Config, "qwen3": Qwen3Config}
_VISION = {"siglip": (SiglipVisionConfig, SiglipVisionModel), "clip": (CLIPVisionConfig, CLIPVisionModel)}
# per-family pixel normalization (what each tower was trained with)
IMAGE_MEAN_STD = {"siglip": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
                  "clip": ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711))}


# an HF model folder's files (transformers' names; a dexvla checkpoint's are dexvla.checkpoint_files')
HF_CONFIG = "config.json"
SAFE_WEIGHTS = "model.safetensors"
SAFE_WEIGHTS_INDEX = "model.safetensors.index.json"
# what transformers would otherwise load with torch.load (a pickle) or from other formats
PICKLED_WEIGHTS = ("pytorch_model.bin", "pytorch_model.bin.index.json", "adapter_model.bin")
EXPLICIT_WEIGHTS_KEY = "transformers_weights"  # a config.json entry naming the weights file to load


def is_folder(name: str) -> bool:
    return (Path(name) / HF_CONFIG).is_file()


def _safetensors_only(folder: Path) -> None:
    """Refuse (CheckpointError) an HF folder whose weights ``from_pretrained`` could only get by unpickling: no
    safetensors file, a config naming other weights, or a safetensors index naming other shards."""
    named = read_json_file(folder, HF_CONFIG).get(EXPLICIT_WEIGHTS_KEY)
    if named is not None and not (isinstance(named, str)
                                  and named.endswith((".safetensors", ".safetensors.index.json"))):
        raise CheckpointError(f"{folder / HF_CONFIG}: {EXPLICIT_WEIGHTS_KEY} names {named!r}, not safetensors "
                              f"weights; pickled weights are never loaded")
    candidates = [named] if named else [SAFE_WEIGHTS, SAFE_WEIGHTS_INDEX]
    present = [n for n in candidates if (folder / n).is_file()]
    if not present:
        pickled = [n for n in PICKLED_WEIGHTS if (folder / n).exists()]
        held = f"; it holds {', '.join(pickled)}: pickled weights, which are never loaded" if pickled else ""
        raise CheckpointError(f"{folder}: no safetensors weights ({' or '.join(candidates)}){held}: convert them to "
                              f"safetensors to use this folder")
    if present[0].endswith(".index.json"):
        weight_map = read_json_file(folder, present[0]).get("weight_map")
        if not isinstance(weight_map, dict) or not all(isinstance(v, str) and v.endswith(".safetensors")
                                                       for v in weight_map.values()):
            raise CheckpointError(f"{folder / present[0]}: its weight_map must name .safetensors shards only")


def hf_folder(name: str, weights: bool = False) -> str:
    """``name``, a local HF folder, checked before ``transformers`` reads it: no custom code (``auto_map``) and,
    with ``weights``, safetensors weights only. CheckpointError (one line, naming the file) otherwise."""
    folder = Path(name)
    refuse_custom_code(folder)
    if weights:
        _safetensors_only(folder)
    return name


def _no_custom_code(config: dict[str, Any], what: str) -> None:
    if CUSTOM_CODE_KEY in config:
        raise CheckpointError(f"the recorded {what} architecture names custom code ({CUSTOM_CODE_KEY}): refused")


def _unknown(kind: str, name: str, presets: dict) -> ValueError:
    return ValueError(f"{kind} {name!r} is neither a preset ({', '.join(presets)}) nor a local HF folder "
                      f"with a config.json")


def llm_config(name: str, vocab_size: int) -> PretrainedConfig:
    """The config of LLM ``name`` (a preset or a folder); presets take the tokenizer's vocab size."""
    if is_folder(name):
        return AutoConfig.from_pretrained(hf_folder(name), local_files_only=True, trust_remote_code=False)
    if name not in LLM_PRESETS:
        raise _unknown("llm", name, LLM_PRESETS)
    kw = dict(LLM_PRESETS[name])
    family = kw.pop("family")
    kw["vocab_size"] = max(vocab_size, kw.get("vocab_size", 0))
    return _LLM_CONFIGS[family](**kw)


def build_llm(name: str, vocab_size: int, attn_implementation: str = "sdpa") -> PreTrainedModel:
    """A causal LM: weights from a folder, or a random init of a preset, with room for ``vocab_size`` tokens."""
    if is_folder(name):
        model = AutoModelForCausalLM.from_pretrained(hf_folder(name, weights=True), local_files_only=True,
                                                     dtype=torch.float32, attn_implementation=attn_implementation,
                                                     use_safetensors=True, trust_remote_code=False)
    else:
        cfg = llm_config(name, vocab_size)
        cfg._attn_implementation = attn_implementation
        model = AutoModelForCausalLM.from_config(cfg, trust_remote_code=False)
    if model.get_input_embeddings().num_embeddings < vocab_size:
        model.resize_token_embeddings(vocab_size, mean_resizing=False)
    return model


def llm_from_arch(config: dict[str, Any], attn_implementation: str = "sdpa") -> PreTrainedModel:
    """A randomly initialized LLM of the architecture a checkpoint recorded (its weights load after)."""
    _no_custom_code(config, "LLM")
    family = config.get("model_type")
    if family not in _LLM_CONFIGS:
        cfg = AutoConfig.for_model(**config)
    else:
        cfg = _LLM_CONFIGS[family](**{k: v for k, v in config.items() if k != "model_type"})
    cfg._attn_implementation = attn_implementation
    return AutoModelForCausalLM.from_config(cfg, trust_remote_code=False)


def vision_from_arch(config: dict[str, Any]) -> tuple[PreTrainedModel, str]:
    """A randomly initialized vision tower of a recorded architecture."""
    _no_custom_code(config, "vision tower")
    family = str(config.get("model_type", "")).replace("_vision_model", "")
    if family not in _VISION:
        raise ValueError(f"recorded vision tower type {config.get('model_type')!r} is not one of {sorted(_VISION)}")
    cfg_cls, model_cls = _VISION[family]
    return model_cls(cfg_cls(**{k: v for k, v in config.items() if k != "model_type"})), family


def architecture(model: PreTrainedModel) -> dict[str, Any]:
    """A module's config as a JSON-able dict (what a checkpoint records to rebuild it without its source)."""
    return model.config.to_dict()


def vision_family(name: str) -> str:
    if is_folder(name):
        cfg = AutoConfig.from_pretrained(hf_folder(name), local_files_only=True, trust_remote_code=False)
        family = getattr(cfg, "model_type", "").replace("_vision_model", "")
    elif name in VISION_PRESETS:
        family = VISION_PRESETS[name]["family"]
    else:
        raise _unknown("vision tower", name, VISION_PRESETS)
    if family not in _VISION:
        raise ValueError(f"vision tower {name!r}: model type {family!r} is not one of {sorted(_VISION)}")
    return family


def build_vision(name: str, image_size: int) -> tuple[PreTrainedModel, str]:
    """(vision model, family): a SigLIP or CLIP vision tower from a folder or a preset at ``image_size``.

    A folder holding a full CLIP/SigLIP model (text + vision) loads its vision half."""
    family = vision_family(name)
    cfg_cls, model_cls = _VISION[family]
    if is_folder(name):
        model = model_cls.from_pretrained(hf_folder(name, weights=True), local_files_only=True, dtype=torch.float32,
                                          use_safetensors=True, trust_remote_code=False)
        if model.config.image_size != image_size:
            raise ValueError(f"vision tower {name!r} takes {model.config.image_size}px images; set "
                             f"model.image_size={model.config.image_size}")
        return model, family
    kw = dict(VISION_PRESETS[name])
    kw.pop("family")
    return model_cls(cfg_cls(image_size=image_size, **kw)), family
