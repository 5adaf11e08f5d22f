"""The inference stages of a checkpoint's policy, and where they come from.

A policy acts through the stages it trained with: the data pipeline (Chunk -> DeltaActions -> Normalize ->
PadDims) and the processor. :func:`build_pipeline` and :func:`build_processor` build them from an Exp's sections
(:class:`~dexvla.exp.base.BaseExp`'s methods of those names call them). An Exp class may override those methods
(:data:`INFERENCE_METHODS`); its checkpoints are then served with that class, which must be loadable where they
are served. :func:`checkpoint_recipe` gives the one or the other: the checkpoint's own Exp when its class is
loadable here, else a :class:`SavedRecipe` of its saved sections, once exp.json's ``exp_overrides`` show that
nothing serving calls is lost that way.
"""

from __future__ import annotations

import importlib
import logging
import sys
from dataclasses import dataclass
from typing import Any, Protocol

from transformers import PreTrainedTokenizerBase

from ..checkpoint_files import CheckpointError
from ..config import ActionConfig, TokenizerConfig
from ..data.errors import DexdataError
from ..data.meaning import resolve_action_mode
from ..data.stats import NORM_STATS_FILE, NormStats
from ..data.transforms import Chunk, DeltaActions, Normalize, PadDims, Pipeline
from ..fields import Config, from_dict
from .base import PolicyConfig, VLAPolicy
from .checkpoint import Checkpoint
from .processor import Processor
from .registry import policy_class
from .types import DatasetInfo

log = logging.getLogger("dexvla.checkpoint")
INFERENCE_METHODS = ("build_pipeline", "build_processor")  # the Exp methods a checkpoint's policy is rebuilt with


class Recipe(Protocol):
    """What builds a policy's inference stages: an Exp, or a :class:`SavedRecipe`; ``model`` is its policy config."""

    model: PolicyConfig

    def build_pipeline(self, stats: NormStats, info: DatasetInfo) -> Pipeline: ...
    def build_processor(self, tokenizer: PreTrainedTokenizerBase, policy: VLAPolicy,
                        image_keys: list[str]) -> Processor: ...


def build_pipeline(action: ActionConfig, model: PolicyConfig, stats: NormStats, info: DatasetInfo) -> Pipeline:
    """Chunk -> DeltaActions -> Normalize -> PadDims (the stages shared by training and inference); an ``auto``
    action mode is the one the dataset's action meaning calls for. The dims go to the slots ``info`` records
    (``action_index``, ``state_index``), else ``action.pad_index``'s, else the first ones (checkpoints saved before
    the slots were recorded)."""
    mode = resolve_action_mode(action.mode, info.action_meaning, "exp.json dataset.action_meaning")
    if stats.action_mode != mode or stats.horizon != model.horizon:
        raise DexdataError(NORM_STATS_FILE, f"describes {stats.action_mode} actions over {stats.horizon} steps, "
                                            f"the Exp trains {mode} over {model.horizon}: `dexvla data stats "
                                            f"DATASET --action-mode {mode} --horizon {model.horizon}` writes "
                                            f"matching ones")
    if info.state_dim and "state" not in stats.stats:
        raise DexdataError(NORM_STATS_FILE, f"has no 'state' statistics, and the dataset's state has "
                                            f"{info.state_dim} dims (the model would see it unnormalized): rerun "
                                            "`dexvla data stats` (or --task norm_stats)")
    return Pipeline([
        Chunk(model.horizon, pad=action.pad),
        DeltaActions(mode, info.non_delta_dims, info.periodic_dims, info.periodic_range),
        Normalize(stats.stats, action.norm_method, clip=action.clip,
                  keys=("state", "actions") if info.state_dim else ("actions",)),
        PadDims(model.action_dim, info.action_index or action.pad_index or None, state_index=info.state_index or None),
    ])


def build_processor(tokenizer_cfg: TokenizerConfig, model: PolicyConfig, tokenizer: PreTrainedTokenizerBase,
                    policy: VLAPolicy, image_keys: list[str]) -> Processor:
    """The processor of ``policy``: its prompt template and views at the model's image size."""
    return Processor(tokenizer, image_keys, policy.vlm.tokens_per_image, model.vlm.image_size,
                     template=tokenizer_cfg.prompt_template, max_prompt_tokens=tokenizer_cfg.max_prompt_tokens)


@dataclass
class SavedRecipe:
    """The stages of a checkpoint whose Exp class is not loadable here, from its saved sections (what the
    registered Exp of its policy would build: no policy's Exp overrides :data:`INFERENCE_METHODS`)."""

    action: ActionConfig
    tokenizer: TokenizerConfig
    model: PolicyConfig

    def build_pipeline(self, stats: NormStats, info: DatasetInfo) -> Pipeline:
        return build_pipeline(self.action, self.model, stats, info)

    def build_processor(self, tokenizer: PreTrainedTokenizerBase, policy: VLAPolicy,
                        image_keys: list[str]) -> Processor:
        return build_processor(self.tokenizer, self.model, tokenizer, policy, image_keys)


def model_config(ck: Checkpoint) -> PolicyConfig:
    """The policy config config.json records, as its policy's config class."""
    try:
        cls = policy_class(ck.policy)
        return from_dict(cls.config_class, ck.model, f"{ck.config_path}: model")
    except KeyError as e:
        raise CheckpointError(f"{ck.config_path}: {e.args[0]}") from None
    except ValueError as e:
        raise CheckpointError(str(e)) from None


def rebuild_exp(cls: type, ck: Checkpoint) -> Any:
    """An instance of Exp class ``cls`` with the checkpoint's sections, its model config config.json's."""
    try:
        exp = from_dict(cls, ck.sections, f"{ck.exp_path}: config")
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    exp.model = model_config(ck)
    return exp


def exp_class(ck: Checkpoint, import_modules: bool = True) -> type | None:
    """The checkpoint's Exp class when it is loadable here: already loaded (a class of the running ``__main__``
    counts) or, with ``import_modules``, importable. With ``import_modules`` False (a checkpoint that is not
    trusted) nothing the checkpoint names is imported. None when it is not loadable and rebuilding without it
    loses nothing serving calls; a CheckpointError saying how to make it loadable when it would lose an override
    of :data:`INFERENCE_METHODS`; a warning for a checkpoint saved before overrides were recorded."""
    cls = _resolve(ck.exp, import_modules)
    if cls is not None:
        return cls
    lost = [m for m in ck.exp_overrides or [] if m in INFERENCE_METHODS]
    if lost:
        script = ": it ran as a script" if ck.exp.startswith("__main__") else ""
        raise CheckpointError(f"{ck.exp_path}: its Exp {ck.exp} overrides {', '.join(lost)}, which cannot be loaded "
                              f"here (its module is not importable{script}); move the class into an importable module "
                              f"(on PYTHONPATH) and train again, or serve it from its own script (--task inference)")
    if ck.exp_overrides is None and ck.exp:
        log.warning("%s: its Exp %s is not importable here; rebuilt from its saved config without any methods it "
                    "overrode (checkpoint saved before exp_overrides were recorded)", ck.exp_path, ck.exp)
    return None


def checkpoint_recipe(ck: Checkpoint, import_modules: bool = True) -> Recipe:
    """What builds the checkpoint's inference stages: its own Exp (see :func:`exp_class`), else its saved sections."""
    cls = exp_class(ck, import_modules)
    if cls is not None:
        return rebuild_exp(cls, ck)
    try:
        action = from_dict(ActionConfig, ck.sections.get("action", {}), f"{ck.exp_path}: config.action")
        tokenizer = from_dict(TokenizerConfig, ck.sections.get("tokenizer", {}), f"{ck.exp_path}: config.tokenizer")
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    return SavedRecipe(action, tokenizer, model_config(ck))


def _resolve(spec: str, import_modules: bool) -> type | None:
    """The Exp class ``module:qualname`` names, if its module is loaded (``__main__``: the running script) or, with
    ``import_modules``, importable: a config class with the inference methods."""
    module, _, qualname = spec.partition(":")
    if not module:
        return None
    try:
        if module == "__main__" or not import_modules:
            obj: Any = sys.modules[module]
        else:
            obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError, KeyError):
        return None
    if isinstance(obj, type) and issubclass(obj, Config) and all(callable(getattr(obj, m, None))
                                                                 for m in INFERENCE_METHODS):
        return obj
    return None
