"""pi0 on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/pi0_pick_cube_exp.py --task train

A flow-matching expert (half the LLM's width) attends to the VLM's keys and values; 10 Euler steps at
inference reuse the prompt's keys and values. Actions are absolute and z-scored, as pi0 trains them.
"""

from dataclasses import dataclass, field

from dexvla.exp import DataConfig, OptimizerConfig, Pi0Config, Pi0Exp, TrainerConfig, VLMConfig


@dataclass
class PickCubePi0Exp(Pi0Exp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/pi0_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(
        lr=1e-3, betas=[0.9, 0.95], warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    model: Pi0Config = field(default_factory=lambda: Pi0Config(vlm=VLMConfig(image_size=96), horizon=16))


if __name__ == "__main__":
    PickCubePi0Exp.main()
