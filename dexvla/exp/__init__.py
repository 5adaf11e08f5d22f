"""The experiment layer: config sections, BaseExp and one Exp per policy (``python my_exp.py --task ...``). The top
layer of dexvla: it imports training, serving and every policy; nothing below imports it."""

from ..config import ActionConfig, DataConfig, InferenceConfig, OptimizerConfig, TokenizerConfig, TrainerConfig
from ..models.vlm import VLMConfig
from ..policies.cogact import CogACTConfig
from ..policies.discrete import DiscreteConfig
from ..policies.memvla import MemVLAConfig
from ..policies.oft import OFTConfig
from ..policies.pi0 import Pi0Config
from ..policies.pi05 import Pi05Config
from .base import EXPS, BaseExp, register_exp
from .load import load_exp
from .policies import CogACTExp, DiscreteExp, MemVLAExp, OFTExp, Pi0Exp, Pi05Exp

__all__ = ["ActionConfig", "BaseExp", "CogACTConfig", "CogACTExp", "DataConfig", "DiscreteConfig", "DiscreteExp",
           "EXPS", "InferenceConfig", "MemVLAConfig", "MemVLAExp", "OFTConfig", "OFTExp", "OptimizerConfig",
           "Pi0Config", "Pi0Exp", "Pi05Config", "Pi05Exp", "TokenizerConfig", "TrainerConfig", "VLMConfig", "load_exp",
           "register_exp"]
