"""pi0.5 on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/pi05_pick_cube_exp.py --task train

pi0's flow-matching expert, with the flow time through adaptive RMSNorm and the state as 256-bin tokens in the
prompt. Knowledge insulation: the VLM learns the chunk's FAST tokens (a vocabulary fitted on this dataset's chunks
when training starts, saved with every checkpoint as fast_tokenizer.json) while the expert attends to its keys and
values behind a gradient stop. Inference runs the expert alone: 10 Euler steps reusing the prompt's keys and values.
Actions are quantile-normalized, as pi0.5 trains them.

The recipe, found by measurement on the end-to-end demo's data (bench/RESULTS.md, "Every policy with a spatial
readout"): a spatial readout of every view the data gives (``model.readout_views=-1``), added to each of the
expert's action tokens (read from the tower's features detached: knowledge insulation holds for it too); 8-step
chunks relative to the current state (``action.mode=relative``, ``model.horizon=8``); no state tokens
(``model.use_state=false``: the views show where the arm is); colour jitter without crop and an EMA of the weights,
as OFT's recipe; 4000 steps (on 60 demos with the wrist view: 10/20 after 2000 steps, 18/20 after 4000).
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import DataConfig, OptimizerConfig, Pi05Config, Pi05Exp, TrainerConfig, VLMConfig


@dataclass
class PickCubePi05Exp(Pi05Exp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/pi05_pick_cube", max_steps=4000, batch_size=16, save_every=1000, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(
        lr=1e-3, betas=[0.9, 0.95], warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative", norm_method="quantile",
                                                                      clip=None))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: Pi05Config = field(default_factory=lambda: Pi05Config(vlm=VLMConfig(image_size=96), horizon=8,
                                                                 use_state=False, readout_views=-1))


if __name__ == "__main__":
    PickCubePi05Exp.main()
