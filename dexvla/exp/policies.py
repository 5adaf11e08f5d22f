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
from .base import BaseExp, log, register_exp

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
        """Groups of ``group_size`` frames of one episode, ``memory_stride`` apart, in time order, starting where
        ``group_start`` says: "episode", at each of the first stride's frames (every phase of the stride, the memory
        holding the episode from its start); "any", at every frame that leaves room (consecutive frames: windows side
        by side, the last ending at the episode's end). Episodes shorter than a group's span are left out (logged)."""
        g, s = self.model.group_size, self.model.stride
        if self.trainer.batch_size % g:
            raise ConfigError(f"trainer.batch_size ({self.trainer.batch_size}) must be a multiple of "
                              f"model.group_size ({g})")
        span = (g - 1) * s + 1  # frames from a group's first to its last
        groups = []
        start = short = 0
        for ref in reader.episodes:
            room = ref.frames - span + 1  # starts that leave room for the group
            if self.model.group_start == "episode":
                firsts = list(range(min(s, room)))
            else:
                firsts = list(range(0, room, 1 if s > 1 else g))
                if firsts and firsts[-1] != room - 1:
                    firsts.append(room - 1)
            groups += [[start + f + k * s for k in range(g)] for f in firsts]
            short += not firsts
            start += ref.frames
        covered = len({i for group in groups for i in group})
        if groups and covered < 0.9 * start:
            log.warning("training groups hold %d of the %d frames (%d frames %d apart from each start; the longest "
                        "episode has %d): raise model.group_size to train on the rest", covered, start, g, s,
                        max(ref.frames for ref in reader.episodes))
        if short and groups:
            log.warning("%d of %d episodes are shorter than the %d frames a group spans (model.group_size %d "
                        "frames, model.memory_stride %d apart) and are left out", short, len(reader.episodes),
                        span, g, s)
        if not groups:
            longest = max((ref.frames for ref in reader.episodes), default=0)
            raise ConfigError(f"no episode has the {span} frames a group spans (model.group_size {g} frames, "
                              f"model.memory_stride {s} apart); the longest has {longest}")
        return GroupedShardedSampler(groups, info, seed=self.trainer.seed, shuffle=True, drop_last=True)
