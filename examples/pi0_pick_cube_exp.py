"""pi0 on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/pi0_pick_cube_exp.py --task train

A flow-matching expert (half the LLM's width) attends to the VLM's keys and values; 10 Euler steps at
inference reuse the prompt's keys and values. Actions are z-scored, as pi0 trains them.

The recipe, found by measurement on the end-to-end demo's data (bench/RESULTS.md, "Every policy with a spatial
readout"): a spatial readout of every view the data gives (``model.readout_views=-1``), added to each of the
expert's action tokens (on 60 demos with the wrist view, 2000 steps: 15/20 with it, 1/20 without; 4000 steps, these
defaults: 20/20); 8-step chunks
relative to the current state (``action.mode=relative``, ``model.horizon=8``); no state token
(``model.use_state=false``: the views show where the arm is); colour jitter without crop and an EMA of the weights,
as OFT's recipe.
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import DataConfig, OptimizerConfig, Pi0Config, Pi0Exp, TrainerConfig, VLMConfig


@dataclass
class PickCubePi0Exp(Pi0Exp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/pi0_pick_cube", max_steps=4000, batch_size=16, save_every=1000, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(
        lr=1e-3, betas=[0.9, 0.95], warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative", norm_method="zscore", clip=None))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: Pi0Config = field(default_factory=lambda: Pi0Config(vlm=VLMConfig(image_size=96), horizon=8,
                                                               use_state=False, readout_views=-1))


if __name__ == "__main__":
    PickCubePi0Exp.main()
