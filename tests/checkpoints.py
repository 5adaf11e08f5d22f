"""A real tiny checkpoint, saved by the real trainer (one step of a tiny OFT on a small procedural dataset,
a few seconds on a CPU), and the edits the checkpoint tests make to copies of it."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dexvla.checkpoint_files import write_manifest


def train_tiny_checkpoint(root: Path, policy: str = "oft", steps: int = 1, overrides: tuple[str, ...] = (),
                          dataset: Path | None = None) -> Path:
    """Train ``steps`` steps of a tiny ``policy`` (oft, pi0, pi05, discrete or memvla, whose DiT is the tiny one and
    groups two frames; ``overrides``: ``--set`` assignments) on ``dataset`` (default: a small procedural one under
    ``root``) and return the checkpoint folder (``root/run/checkpoint-<steps>``)."""
    import torch

    from dexvla.data.synthetic import write_synthetic
    from dexvla.exp import DiscreteExp, MemVLAExp, OFTExp, Pi0Exp, Pi05Exp
    from dexvla.fields import apply_override

    if dataset is None:
        dataset = write_synthetic(root / "dataset", episodes=2, length=8, size=(32, 32), progress=False)
    exp = {"oft": OFTExp, "pi0": Pi0Exp, "pi05": Pi05Exp, "discrete": DiscreteExp, "memvla": MemVLAExp}[policy]()
    if policy == "memvla":
        exp.model.dit_size, exp.model.group_size, exp.model.per_tokens = "tiny", 2, 2
    for assignment in overrides:
        apply_override(exp, assignment)
    exp.data.dataset_path, exp.data.num_workers = str(dataset), 0
    t = exp.trainer
    t.output_dir, t.max_steps, t.save_every, t.batch_size, t.device = str(root / "run"), steps, steps, 2, "cpu"
    t.progress, t.tensorboard, t.log_every = False, False, 1
    exp.model.vlm.image_size, exp.model.horizon = 32, 4
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return exp.train()
    finally:
        torch.set_num_threads(threads)


def copy_checkpoint(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def edit_json(folder: Path, name: str, edit: Callable[[dict[str, Any]], None], reseal: bool = True) -> None:
    """Change ``folder/name`` in place; ``reseal``: record the edit in the manifest (as a deliberate edit would
    be), so that what the test exercises is not the manifest's size check."""
    path = folder / name
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=1))
    if reseal:
        write_manifest(folder)


def flip_last_byte(path: Path) -> None:
    """Corrupt ``path`` without changing its size (the last byte of a safetensors file is tensor data)."""
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
