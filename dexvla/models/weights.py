"""Model weights in safetensors files: a state dict written with tied tensors stored once (the aliases in the
file's metadata), read back on the CPU with the aliases restored, and copied into a model in place. Safetensors
only, a format that holds no code. Checkpoints (:mod:`dexvla.train.checkpoint`) write with :func:`write_tensors`; the
runtime policy loads with :func:`load_model_weights`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from ..checkpoint_files import MODEL_FILE, CheckpointError, MissingCheckpointFile, one_line

ALIASES_KEY = "dexvla.aliases"  # the metadata entry that maps a tied tensor's names to the one stored


def _view_identity(t: torch.Tensor) -> tuple | None:
    """What makes two tensors the same view of the same memory; None for ones that share nothing."""
    if t.numel() == 0 or t.device.type == "meta":
        return None
    ptr = t.untyped_storage().data_ptr()
    if ptr == 0:
        return None
    return (t.device, ptr, t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)


def write_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
    """Save ``tensors`` with safetensors. Names that are the same view of the same memory (tied weights)
    are stored once, the others recorded as aliases in the metadata; other tensors sharing memory are
    copied; everything is made contiguous and moved to the CPU, dtypes kept."""
    kept: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}
    by_view: dict[tuple, str] = {}
    storages: set[tuple] = set()
    for name, t in tensors.items():
        if not isinstance(name, str):
            raise ValueError(f"{path.name}: tensor name {name!r} is not a string")
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{path.name}: {name!r} is a {type(t).__name__}, not a tensor")
        if t.layout != torch.strided or t.device.type == "meta":
            raise ValueError(f"{path.name}: {name!r} is a {t.layout} tensor on {t.device}; "
                             "only dense tensors are saved")
        t = t.detach()
        ident = _view_identity(t)
        if ident is not None:
            if ident in by_view:
                aliases[name] = by_view[ident]
                continue
            by_view[ident] = name
            shared = ident[:2] in storages
            storages.add(ident[:2])
        else:
            shared = False
        t = t.to("cpu")
        if shared or not t.is_contiguous():
            t = t.clone(memory_format=torch.contiguous_format)
        kept[name] = t
    metadata = {"format": "pt"}
    if aliases:
        metadata[ALIASES_KEY] = json.dumps(aliases, sort_keys=True)
    save_file(kept, str(path), metadata=metadata)


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file on the CPU, aliases (tied names) pointing at the same tensor."""
    if not path.is_file():
        raise MissingCheckpointFile(f"{path}: missing")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file: {one_line(e)}") from None
    if ALIASES_KEY in metadata:
        try:
            aliases = json.loads(metadata[ALIASES_KEY])
            for alias, target in aliases.items():
                tensors[alias] = tensors[target]
        except (json.JSONDecodeError, AttributeError, KeyError, TypeError) as e:
            raise CheckpointError(f"{path}: bad alias table in the metadata: {one_line(e)}") from None
    return tensors


# ----------------------------------------------------------------------------------------------------------
# model weights

def _names(keys: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... (+{len(keys) - limit} more)" if len(keys) > limit else "")


def load_model_weights(folder: str | Path, model: torch.nn.Module, strict: bool = True) -> None:
    """Copy ``folder/model.safetensors`` (or the safetensors file ``folder`` itself) into ``model``.

    Parameters are filled in place, so tied modules stay tied and keep their device; values are cast to
    the model's dtypes. ``strict``: missing and unexpected keys are an error (a one-line ValueError naming
    the file and the keys); shape mismatches always are."""
    folder = Path(folder)
    path = folder if folder.is_file() else folder / MODEL_FILE
    tensors = read_tensors(path)
    expected = model.state_dict()
    missing = [k for k in expected if k not in tensors]
    unexpected = [k for k in tensors if k not in expected]
    mismatched = [f"{k} {tuple(tensors[k].shape)} vs model {tuple(v.shape)}"
                  for k, v in expected.items() if k in tensors and tensors[k].shape != v.shape]
    problems = []
    if strict and missing:
        problems.append(f"missing keys: {_names(missing)}")
    if strict and unexpected:
        problems.append(f"unexpected keys: {_names(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches: {_names(mismatched)}")
    if problems:
        raise CheckpointError(f"{path}: does not fit {type(model).__name__}: " + "; ".join(problems))
    with torch.no_grad():
        model.load_state_dict({k: v for k, v in tensors.items() if k in expected}, strict=False)
