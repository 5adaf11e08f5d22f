"""The experiment's config sections, re-exported from their home :mod:`dexvla.config` (a leaf, so that the layers
below the experiment read them without loading it) for code that imports them from here."""

from ..config import (ActionConfig, DataConfig, InferenceConfig, OptimizerConfig, TokenizerConfig,  # noqa: F401
                      TrainerConfig)
