"""CogACT on the pick_cube twin, sized for a laptop CPU (tiny Qwen2 + SigLIP, DiT-tiny, 96 px views).

    dostwins collect --task pick_cube --controller ee_abs --episodes 50 --size 96 96 --workers 2 \\
        --out data/pick_cube_abs
    python examples/cogact_pick_cube_exp.py --task train
    python examples/cogact_pick_cube_exp.py --task check       # first-action error and latency on dataset frames
    python examples/cogact_pick_cube_exp.py --task inference   # serve it on 127.0.0.1:8000
    dostwins eval runs/cogact_pick_cube/checkpoint-00004000 --suite demo --workers 2

The recipe, found by measurement on the end-to-end demo's data (bench/RESULTS.md, "Every policy with a spatial
readout"): a spatial readout of every view the data gives (``model.readout_views=-1``), added to the cognition
feature the DiT is conditioned on; chunks relative to the current state (``action.mode=relative``); colour jitter
without crop and an EMA of the weights, as OFT's recipe; 4000 steps (the DiT learns more slowly than OFT's head:
on 60 demos with the wrist view 3/20 after 1000 steps, 9/20 after 2000, 18/20 after 4000; without the readout 15/20
after 4000, within what 20 episodes tell apart). Those figures are of the wrist view alone (``--set
'data.image_keys=["wrist"]'``, what the end-to-end demo trains); with both of the demo data's views, this Exp's
default, the same 4000 steps gave 11/20 (one seed each: the second view did not help this tiny model at 96 px).

Swap in real weights with ``--set model.vlm.llm=/path/to/Qwen2.5-0.5B --set model.vlm.vision=/path/to/siglip
--set tokenizer.path=/path/to/Qwen2.5-0.5B`` (local folders) and a bigger head (``model.dit_size=B``).
"""

from dataclasses import dataclass, field

from dexvla.config import ActionConfig, AugmentConfig
from dexvla.exp import CogACTConfig, CogACTExp, DataConfig, OptimizerConfig, TrainerConfig, VLMConfig


@dataclass
class PickCubeCogACTExp(CogACTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        output_dir="runs/cogact_pick_cube", max_steps=4000, batch_size=16, save_every=1000, log_every=20,
        ema_decay=0.999))
    optimizer: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=1e-3, warmup_steps=100))
    data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube_abs"))
    action: ActionConfig = field(default_factory=lambda: ActionConfig(mode="relative"))
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(
        brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02))
    model: CogACTConfig = field(default_factory=lambda: CogACTConfig(
        vlm=VLMConfig(image_size=96), dit_size="tiny", horizon=8, readout_views=-1))


if __name__ == "__main__":
    PickCubeCogACTExp.main()
