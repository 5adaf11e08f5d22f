"""OpenVLA-OFT on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/oft_pick_cube_exp.py --task train

The whole 8-step chunk comes out of one forward pass (parallel decoding); add ``--set model.use_film=true`` to
steer the vision tower with the instruction (FiLM).

The recipe, found by measurement on the end-to-end demo's data (bench/RESULTS.md, "The end-to-end demo"):
- a spatial readout of every view the data gives (``model.readout_views=-1``, dexvla.models.readout): without
  it the tiny model never learned where the cube is (its chunks did not change when another episode's images
  were swapped in, at 1-4/20 success); with it 14/20 after 1000 steps on 60 demos with both views, and 18/20
  with the wrist view alone (``--set 'data.image_keys=["wrist"]'``, what the end-to-end demo trains: 19/20 in
  `make demo`);
- chunks relative to the current state (``action.mode=relative``): the cube's offset is what the first chunk
  carries, where per-step deltas spread it thin;
- no proprio token (``model.use_proprio=false``): the views show where the arm is;
- colour jitter but no crop (a crop moves the cube in the view), and an EMA of the weights
  (``trainer.ema_decay``).
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import DataConfig, OFTConfig, OFTExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PickCubeOFTExp(OFTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/oft_pick_cube", max_steps=2000, batch_size=16, save_every=500, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative"))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: OFTConfig = field(default_factory=lambda: OFTConfig(vlm=VLMConfig(image_size=96), horizon=8,
                                                               use_proprio=False, readout_views=-1))


if __name__ == "__main__":
    PickCubeOFTExp.main()
