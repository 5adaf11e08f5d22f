"""pi0.5 on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/pi05_pick_cube_exp.py --task train

pi0's flow-matching expert, with the flow time through adaptive RMSNorm and the state as 256-bin tokens in the
prompt. Knowledge insulation: the VLM learns the chunk's FAST tokens (a vocabulary fitted on this dataset's chunks
when training starts, saved with every checkpoint as fast_tokenizer.json) while the expert attends to its keys and
values behind a gradient stop. Inference runs the expert alone: 10 Euler steps reusing the prompt's keys and values.
Actions are absolute and quantile-normalized, as pi0.5 trains them.
"""

from dataclasses import dataclass, field

from dexvla.exp import DataConfig, OptimizerConfig, Pi05Config, Pi05Exp, TrainerConfig, VLMConfig


@dataclass
class PickCubePi05Exp(Pi05Exp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/pi05_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(
        lr=1e-3, betas=[0.9, 0.95], warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    model: Pi05Config = field(default_factory=lambda: Pi05Config(vlm=VLMConfig(image_size=96), horizon=16))


if __name__ == "__main__":
    PickCubePi05Exp.main()
