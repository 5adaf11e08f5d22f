"""OpenVLA-OFT on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/oft_pick_cube_exp.py --task train

The whole 8-step chunk comes out of one forward pass (parallel decoding) with the robot state as a
proprio token; add ``--set model.use_film=true`` to steer the vision tower with the instruction (FiLM).

The training views get a mild random-resized crop and colour jitter (``augment``) and the checkpoint deploys an EMA
of the weights (``trainer.ema_decay``). On the end-to-end demo's data (bench/results_demo_recipe.json) this reached
5/20 after 1000 steps and 3/20 after 2000, the recipe without them 3-4/20 after 2000: no difference 20 episodes
can show yet; ``--set augment.crop_scale=[1,1] --set augment.crop_ratio=[1,1] --set augment.brightness=0
--set augment.contrast=0 --set augment.saturation=0 --set augment.hue=0 --set trainer.ema_decay=0`` trains without.
"""

from dataclasses import dataclass, field

from dexvla.config import AugmentConfig
from dexvla.exp import DataConfig, OFTConfig, OFTExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PickCubeOFTExp(OFTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/oft_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        crop_scale=[0.9, 1.0], crop_ratio=[0.95, 1.05], brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: OFTConfig = field(default_factory=lambda: OFTConfig(vlm=VLMConfig(image_size=96), horizon=8))


if __name__ == "__main__":
    PickCubeOFTExp.main()
