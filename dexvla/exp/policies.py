"""One Exp per policy: the policy's config section and the defaults that differ from BaseExp's
(learning rates and schedules as the policies' papers train them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..config import ActionConfig, ConfigError, OptimizerConfig
from ..policies.cogact import CogACTConfig
from ..policies.discrete import DiscreteConfig
from ..policies.memvla import MemVLAConfig
from ..policies.oft import OFTConfig
from ..policies.pi0 import Pi0Config
from ..policies.pi05 import Pi05Config
from ..train.dist import DistInfo, GroupedShardedSampler
from .base import BaseExp, register_exp

if TYPE_CHECKING:  # reading datasets needs PyAV
    from ..data.reader import DexdataReader


@register_exp
@dataclass
class DiscreteExp(BaseExp):
    """Discrete action tokens (OpenVLA / RT-2 style), quantile binning."""

    name = "discrete"
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=2e-5))
    model: DiscreteConfig = field(default_factory=DiscreteConfig)


@register_exp
@dataclass
class CogACTExp(BaseExp):
    """CogACT: cognition token -> DiT diffusion head, DDIM sampling with classifier-free guidance."""

    name = "cogact"
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=2e-5))
    model: CogACTConfig = field(default_factory=CogACTConfig)


@register_exp
@dataclass
class OFTExp(BaseExp):
    """OpenVLA-OFT: parallel decoding of the chunk, L1 regression head, proprio token."""

    name = "oft"
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=5e-4))
    model: OFTConfig = field(default_factory=OFTConfig)


@register_exp
@dataclass
class Pi0Exp(BaseExp):
    """pi0: flow-matching action expert sharing attention with the VLM, z-scored absolute actions."""

    name = "pi0"
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(
        lr=2.5e-5, betas=[0.9, 0.95], weight_decay=1e-10, warmup_steps=1000))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="absolute", norm_method="zscore",
                                                                      clip=None))
    model: Pi0Config = field(default_factory=Pi0Config)


@register_exp
@dataclass
class Pi05Exp(Pi0Exp):
    """pi0.5: pi0's flow expert with the flow time through adaptive RMSNorm, the state as prompt tokens, the VLM
    trained on FAST action tokens behind a gradient stop (knowledge insulation); pi0's optimizer, quantile-normalized
    absolute actions."""

    name = "pi05"
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="absolute", norm_method="quantile",
                                                                      clip=None))
    model: Pi05Config = field(default_factory=Pi05Config)


@register_exp
@dataclass
class MemVLAExp(BaseExp):
    """MemoryVLA: CogACT with a per-episode perceptual/cognitive memory, trained on frame groups."""

    name = "memvla"
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=2e-5))
    model: MemVLAConfig = field(default_factory=MemVLAConfig)

    def build_sampler(self, reader: DexdataReader, info: DistInfo) -> GroupedShardedSampler:
        """Whole groups of ``group_size`` consecutive frames, one episode each, in time order."""
        g = self.model.group_size
        if self.trainer.batch_size % g:
            raise ConfigError(f"trainer.batch_size ({self.trainer.batch_size}) must be a multiple of "
                              f"model.group_size ({g})")
        groups = []
        start = 0
        for ref in reader.episodes:
            n = ref.frames
            if n >= g:  # full windows; the last one ends at the episode's end
                firsts = list(range(0, n - g + 1, g))
                if firsts[-1] != n - g:
                    firsts.append(n - g)
                groups += [list(range(start + f, start + f + g)) for f in firsts]
            start += n
        if not groups:
            raise ConfigError(f"no episode has {g} frames (model.group_size)")
        return GroupedShardedSampler(groups, info, seed=self.trainer.seed, shuffle=True, drop_last=True)
