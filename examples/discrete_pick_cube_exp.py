"""Discrete action tokens on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/discrete_pick_cube_exp.py --task train

Each of the 16 padded action dims of each of the 4 chunk steps is one of 256 reserved tokens.
"""

from dataclasses import dataclass, field

from dexvla.exp import DataConfig, DiscreteConfig, DiscreteExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PickCubeDiscreteExp(DiscreteExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/discrete_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    model: DiscreteConfig = field(default_factory=lambda: DiscreteConfig(vlm=VLMConfig(image_size=96), horizon=4))


if __name__ == "__main__":
    PickCubeDiscreteExp.main()
