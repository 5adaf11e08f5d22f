"""MemoryVLA on the push_buttons twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, DiT-tiny, 96 px).

    dostwins collect --task push_buttons --controller ee_abs --episodes 300 --size 96 96 --workers 2 \\
        --out data/push_buttons_abs
    python examples/memvla_push_buttons_exp.py --task train
    dostwins eval runs/memvla_push_buttons/checkpoint-00004000 --suite task:push_buttons --workers 2
    python bench/push_buttons_choices.py runs/memvla_push_buttons/checkpoint-00004000   # which button, by presses

Pressing three buttons in a given order needs to remember which are done: the policy keeps a memory of
the episode's earlier frames, one entry per chunk of 8 (``model.memory_stride``, default the horizon). Training
batches hold groups of 8 frames 8 apart from an episode's start (``model.group_start``), spanning the first 57
of the demos' 63-80 frames, as the memory holds them when the policy runs a chunk at a time.

The best measured so far, not yet a recipe that succeeds (bench/RESULTS.md, "MemoryVLA, the memory's training"):
on 300 demos, 3/20 (Wilson [5%, 36%]). A spatial readout of both views queried by the prompt
(``model.readout_query``: which button comes first is in the words' order), the retrieved memory added to the
current tokens (``model.fusion=add``; the gate that starts near the current tokens gave 0/20), chunks relative to
the state, colour jitter without hue, an EMA, 4000 steps. It heads for the right button 74% of the time before
the first press and 46% / 39% after one / two (the expert: 86% / 61% / 63%); without its memory 4% after two.
Those choices are read along the expert's path, whose motion gives the button away: the first chunk, asked before
any motion, is at chance (``push_buttons_choices.py --closed-loop``, ``--probe``): the colour named first is not
bound to the button of that colour, which is what a recipe for this task still has to solve.
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import DataConfig, MemVLAConfig, MemVLAExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PushButtonsMemVLAExp(MemVLAExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/memvla_push_buttons", max_steps=4000, batch_size=16, save_every=1000, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/push_buttons_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative"))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(brightness=0.2, contrast=0.2, saturation=0.2))
    model: MemVLAConfig = field(default_factory=lambda: MemVLAConfig(
        vlm=VLMConfig(image_size=96), dit_size="tiny", horizon=8, group_size=8, readout_views=-1, readout_query=True,
        fusion="add"))


if __name__ == "__main__":
    PushButtonsMemVLAExp.main()
