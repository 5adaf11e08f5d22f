"""Discrete action tokens on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/discrete_pick_cube_exp.py --task train
    dostwins eval runs/discrete_pick_cube/checkpoint-00002000 --suite demo --workers 2

Each of the 16 padded action dims of each of the 8 chunk steps is one of 256 reserved tokens, decoded greedily one
after another, step 0 first.

The recipe, found by measurement on the end-to-end demo's data (bench/RESULTS.md, "The discrete policy"): a
spatial readout of every view the data gives (``model.readout_views=-1``), which the discrete policy adds to the
input of every position an action token is predicted at (and to the hidden state its logits are read from); 8-step
chunks relative to the current state (``action.mode=relative``, ``model.horizon=8``); colour jitter without crop and
an EMA of the weights, as OFT's recipe. On 60 demos with the wrist view, 2000 steps: 15/20 (10/20 after 1000); with
the readout added to the logits' hidden state alone 3/20 (4-step chunks: 0/20, and 1/20 after 4000 steps): the
policy predicted each token from the ones before and not from where the cube is. Decoding the chunk's last step
first (``model.bins_order=reverse``) also gave 15/20; FAST tokens (``model.action_tokenizer=fast``) 2/20 (5/20 with
the readout at the logits alone).
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import DataConfig, DiscreteConfig, DiscreteExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PickCubeDiscreteExp(DiscreteExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/discrete_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative"))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: DiscreteConfig = field(default_factory=lambda: DiscreteConfig(
        vlm=VLMConfig(image_size=96), horizon=8, readout_views=-1))


if __name__ == "__main__":
    PickCubeDiscreteExp.main()
