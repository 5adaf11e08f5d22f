"""Train a policy on your own Dexdata dataset: the defaults follow the dataset's meta.json.

    dexvla data init DIR --fps 80 --camera front:128x96 --camera wrist:128x96 \\
        --state-names x,y,z,gripper --action-names vx,vy,vz,gripper --action-meaning command --non-delta-dims 3
    dexvla data validate DIR
    dexvla data stats DIR                      # optional: the Exp computes the same ones when they are missing
    python examples/own_data_exp.py --task train --set data.dataset_path=DIR
    python examples/own_data_exp.py --task inference --set data.dataset_path=DIR   # serve the newest checkpoint

What comes from meta.json: the cameras (every one, in order; `--set data.image_keys=[front]` picks some, by name
or `images_N` key), the action mode (`action.mode=auto`: absolute targets are learned as per-step deltas;
delta, relative and command actions as they are stored), the gripper and angle dims, and the run folder
(`runs/own_data/<dataset folder name>`). The chunk is 16 steps, as `dexvla data stats` computes by default, so
statistics written beside the dataset are reused; at a high control rate a longer chunk covers more time
(`--set model.horizon=32`, then `dexvla data stats DIR --horizon 32`). The model is OpenVLA-OFT sized for a CPU
(tiny Qwen2 + SigLIP at 96 px); on a GPU, raise `model.vlm.image_size` and the model size.
"""

from dataclasses import dataclass, field
from pathlib import Path

from dexvla.exp import OFTConfig, OFTExp, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class OwnDataExp(OFTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        max_steps=2000, batch_size=16, save_every=500, log_every=20))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    model: OFTConfig = field(default_factory=lambda: OFTConfig(vlm=VLMConfig(image_size=96), horizon=16))

    @property
    def output_dir(self) -> Path:
        """``trainer.output_dir``, else ``runs/own_data/<the dataset folder's name>``."""
        if self.trainer.output_dir or not self.data.dataset_path:
            return super().output_dir
        return Path("runs/own_data") / Path(self.data.dataset_path).resolve().name


if __name__ == "__main__":
    OwnDataExp.main()
