"""MemoryVLA on the push_buttons twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, DiT-tiny, 96 px).

    dostwins collect --task push_buttons --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/push_buttons_abs
    python examples/memvla_push_buttons_exp.py --task train

Pressing three buttons in a given order needs to remember which are done: the policy keeps a memory of
the episode's earlier frames, one entry per chunk of 8 (``model.memory_stride``, default the horizon). Training
batches hold groups of 8 frames 8 apart from an episode's start (``model.group_start``), spanning the first 57
of the demos' 63-80 frames, as the memory holds them when the policy runs a chunk at a time. No recipe tried so
far succeeds on this task (bench/RESULTS.md, "MemoryVLA, the memory's training").
"""

from dataclasses import dataclass, field

from dexvla.exp import DataConfig, MemVLAConfig, MemVLAExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PushButtonsMemVLAExp(MemVLAExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/memvla_push_buttons", max_steps=2000, batch_size=16, save_every=500, log_every=20))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/push_buttons_abs"))
    model: MemVLAConfig = field(default_factory=lambda: MemVLAConfig(
        vlm=VLMConfig(image_size=96), dit_size="tiny", horizon=8, group_size=8))


if __name__ == "__main__":
    PushButtonsMemVLAExp.main()
