"""Checkpoints: one folder per saved step, written atomically, read back with safetensors and JSON only.

What a folder holds, its file names, the manifest and the refusals are :mod:`dexvla.checkpoint_files` (torch-free,
re-exported here); the weights' safetensors files are :mod:`dexvla.models.weights`; what a checkpoint means (its
configs, dataset info and stats, checked) is read by :func:`dexvla.policies.checkpoint.read_checkpoint`. This
module writes checkpoints and restores what resuming needs. ``trainer_state/`` of a resumable save::

    state.json               step, epoch, samples_seen and the caller's extra keys
    optimizer.json           optimizer state_dict without its tensors ...
    optimizer.safetensors    ... which live here under flat keys (``state.<param_id>.<name>``)
    scheduler.json           LR scheduler state_dict (its JSON-able parts)
    rng.json, rng.safetensors  python, numpy (global + given Generators), torch CPU and CUDA RNG states
    ema.safetensors          EMA weights (when given)

A save builds the folder under a hidden temporary sibling, fsyncs it and renames it into place, so a
crash never leaves an incomplete ``checkpoint-*`` folder; an older folder of the same step is replaced
only once the new one is whole. Readers skip temporary folders; the next save deletes them. One process
(rank 0) saves into an output dir at a time; this module knows nothing about process groups.

Values that JSON cannot hold as they are (tuples, dicts with int keys, numpy arrays, tensors) are
written as tagged objects ``{"__dexvla__": kind, ...}``; tensors go to the sibling safetensors file and
the JSON names their key.
"""

from __future__ import annotations

import fnmatch
import json
import os
import random
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..checkpoint_files import (CHECKPOINT_PREFIX, COMPLETE_MARKER, CONFIG_FILE, CUSTOM_CODE_KEY,  # noqa: F401
                                EMA_FILE, EXP_FILE, MANIFEST_FILE, MODEL_FILE, NORM_STATS_FILE, STATE_FILE,
                                TRAINER_STATE, CheckpointError, MissingCheckpointFile, check_manifest,
                                checkpoint_name, checkpoint_step, dotted, is_complete, latest_checkpoint,
                                list_checkpoints, one_line, read_json_file, refuse_custom_code, write_manifest)
from ..data.fsio import fsync_file, is_leftover, tmp_name
from ..data.stats import DATASET_STATS_GLOB
from ..models.fast import save_attached
from ..models.weights import load_model_weights, read_tensors, write_tensors  # noqa: F401  (re-exported)

# the stems of trainer_state/<stem>.json (+ <stem>.safetensors for their tensors)
OPTIMIZER, SCHEDULER, RNG = "optimizer", "scheduler", "rng"
_TAG = "__dexvla__"
_RESERVED_STATE_KEYS = ("ema",)


class _Unstorable(Exception):
    """A value the JSON codec cannot hold (raised inside the codec, turned into ValueError or a drop)."""


# ----------------------------------------------------------------------------------------------------------
# JSON files


def _write_json(path: Path, data: Any, what: str, *, strict: bool = True) -> None:
    """Write ``data`` as JSON (``strict``: standard JSON, no NaN/Infinity); a value JSON cannot hold is a
    ValueError naming the file and ``what`` was given."""
    try:
        text = json.dumps(data, indent=1 if strict else None, allow_nan=not strict)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path.name}: {what} is not JSON-serialisable: {one_line(e)}") from None
    path.write_text(text + "\n", encoding="utf-8")


def _write_config(path: Path, data: Any, what: str) -> None:
    if not isinstance(data, Mapping):
        raise ValueError(f"{path.name}: {what} must be a dict, got {type(data).__name__}")
    _write_json(path, dict(data), what)



# ----------------------------------------------------------------------------------------------------------
# the codec for state dicts (JSON + tensors)



def _encode(value: Any, path: str, tensors: dict[str, torch.Tensor] | None, dropped: list[str] | None) -> Any:
    """``value`` as JSON data; tensors are moved into ``tensors`` under the key ``path``. With ``dropped``
    given, dict entries the codec cannot hold are left out and their paths recorded; else they raise."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, torch.Tensor):
        if tensors is None:
            raise _Unstorable(f"{path or 'value'} is a tensor")
        key, n = path or "value", 1
        while key in tensors:
            key, n = f"{path}#{n}", n + 1
        tensors[key] = value
        return {_TAG: "tensor", "key": key}
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise _Unstorable(f"{path or 'value'} is a numpy array of dtype {value.dtype}")
        return {_TAG: "ndarray", "dtype": value.dtype.str, "shape": list(value.shape),
                "data": value.ravel().tolist()}
    if isinstance(value, tuple):
        return {_TAG: "tuple", "items": [_encode(v, dotted(path, i), tensors, dropped) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, dotted(path, i), tensors, dropped) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        plain = all(isinstance(k, str) for k in value) and _TAG not in value
        if not plain and not all(k is None or isinstance(k, (bool, int, float, str)) for k in value):
            raise _Unstorable(f"{path or 'value'} has keys that are not str/int/float/bool/None")
        items = []
        for k, v in value.items():
            try:
                items.append((k, _encode(v, dotted(path, k), tensors, dropped)))
            except _Unstorable:
                if dropped is None:
                    raise
                dropped.append(dotted(path, k))
        if plain:
            return dict(items)
        return {_TAG: "dict", "items": [[k, v] for k, v in items]}
    raise _Unstorable(f"{path or 'value'} is a {type(value).__name__}")


def _decode(value: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    if isinstance(value, list):
        return [_decode(v, tensors) for v in value]
    if not isinstance(value, dict):
        return value
    tag = value.get(_TAG)
    if tag is None:
        return {k: _decode(v, tensors) for k, v in value.items()}
    if tag == "tensor":
        key = value["key"]
        if key not in tensors:
            raise ValueError(f"tensor {key!r} is not in the safetensors file")
        return tensors[key]
    if tag == "tuple":
        return tuple(_decode(v, tensors) for v in value["items"])
    if tag == "dict":
        return {k: _decode(v, tensors) for k, v in value["items"]}
    if tag == "ndarray":
        return np.asarray(value["data"], dtype=np.dtype(value["dtype"])).reshape(value["shape"])
    raise ValueError(f"unknown entry kind {tag!r}")


def _write_encoded(folder: Path, stem: str, value: Any, *, kind: str, lenient: bool = False,
                   tensor_file: bool = True) -> None:
    """``folder/<stem>.json`` (+ ``<stem>.safetensors`` for the tensors: always if ``tensor_file``, else
    only when there are any). ``lenient``: parts JSON cannot hold are dropped (listed under ``dropped``)."""
    tensors: dict[str, torch.Tensor] = {}
    dropped: list[str] | None = [] if lenient else None
    try:
        encoded = _encode(value, "", tensors, dropped)
    except _Unstorable as e:
        raise ValueError(f"{stem}.json: cannot store the {kind} state: {e}") from None
    doc: dict[str, Any] = {"kind": kind, "value": encoded}
    if dropped:
        doc["dropped"] = dropped
    if tensor_file or tensors:
        write_tensors(folder / f"{stem}.safetensors", tensors)
    _write_json(folder / f"{stem}.json", doc, f"the {kind} state", strict=False)


def _read_encoded(folder: Path, stem: str, *, kind: str) -> Any:
    """The value written by :func:`_write_encoded`; ``kind`` must match what was recorded."""
    path = folder / f"{stem}.json"
    doc = read_json_file(folder, f"{stem}.json")
    if doc.get("kind") != kind:
        raise CheckpointError(f"{path}: holds the state of a {doc.get('kind')!r}, not of a {kind!r}")
    if "value" not in doc:
        raise CheckpointError(f"{path}: no 'value' field")
    tensor_path = folder / f"{stem}.safetensors"
    tensors = read_tensors(tensor_path) if tensor_path.exists() else {}
    try:
        return _decode(doc["value"], tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: malformed entry: {one_line(e)}") from None


# ----------------------------------------------------------------------------------------------------------
# model weights


def _state_dict_of(model: torch.nn.Module | Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
    if isinstance(model, torch.nn.Module):
        return model.state_dict()
    if isinstance(model, Mapping):
        return model
    raise ValueError(f"{MODEL_FILE}: model must be an nn.Module or a state dict, got {type(model).__name__}")


# ----------------------------------------------------------------------------------------------------------
# RNG states


def _rng_state(generators: Sequence[np.random.Generator] | None) -> dict[str, Any]:
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(legacy=False),
        "generators": [_bit_generator(g, i).state for i, g in enumerate(generators or [])],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def _bit_generator(g: Any, i: int) -> np.random.BitGenerator:
    if not isinstance(g, np.random.Generator):
        raise ValueError(f"generators[{i}] is a {type(g).__name__}, not a numpy Generator")
    return g.bit_generator


def _check_generators(state: dict[str, Any], generators: Sequence[np.random.Generator] | None,
                      path: Path) -> list:
    saved = state.get("generators") or []
    if not isinstance(saved, list):
        raise CheckpointError(f"{path}: 'generators' is not a list")
    if generators is not None and len(saved) != len(generators):
        raise CheckpointError(f"{path}: holds {len(saved)} numpy Generator state(s), {len(generators)} "
                              f"generator(s) given")
    return saved


def _restore_rng(state: dict[str, Any], generators: Sequence[np.random.Generator] | None, path: Path) -> None:
    saved = _check_generators(state, generators, path)
    try:
        random.setstate(state["python"])
        np.random.set_state(state["numpy"])
        torch.set_rng_state(state["torch"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: bad RNG state: {one_line(e)}") from None
    for i, (g, s) in enumerate(zip(generators or [], saved)):
        try:
            _bit_generator(g, i).state = s
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: generators[{i}]: {one_line(e)}") from None
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available():
        for i in range(min(len(cuda), torch.cuda.device_count())):
            torch.cuda.set_rng_state(cuda[i], i)


# ----------------------------------------------------------------------------------------------------------
# saving


def _check_step(step: Any) -> int:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    return int(step)


def _state_json(step: int, state: Mapping[str, Any] | None) -> dict[str, Any]:
    state = dict(state or {})
    if "step" in state and state["step"] != step:
        raise ValueError(f"{STATE_FILE}: state['step']={state['step']!r} disagrees with step={step}")
    for key in _RESERVED_STATE_KEYS:
        if key in state:
            raise ValueError(f"{STATE_FILE}: state key {key!r} is reserved (pass EMA weights as ema_state)")
    for key in state:
        if not isinstance(key, str):
            raise ValueError(f"{STATE_FILE}: state key {key!r} is not a string")
    out = {"step": step, "epoch": 0, "samples_seen": 0}
    out.update((k, v) for k, v in state.items() if k != "step")
    return out


def _write_norm_stats(path: Path, norm_stats: str | Path | Mapping) -> None:
    if isinstance(norm_stats, Mapping):
        _write_json(path, dict(norm_stats), "norm_stats")
        return
    src = Path(norm_stats)
    read_json_file(src.parent, src.name)  # a missing or broken file fails here, naming it
    shutil.copyfile(src, path)


def _write_trainer_state(folder: Path, step: int, *, optimizer: torch.optim.Optimizer | None,
                         optimizer_state: Mapping[str, Any] | None,
                         scheduler: Any, ema_state: Mapping[str, torch.Tensor] | None,
                         state: Mapping[str, Any] | None, generators: Sequence[np.random.Generator] | None) -> None:
    folder.mkdir()
    if optimizer is not None:
        value = optimizer.state_dict() if optimizer_state is None else optimizer_state
        _write_encoded(folder, OPTIMIZER, value, kind=type(optimizer).__name__)
    if scheduler is not None:
        _write_encoded(folder, SCHEDULER, scheduler.state_dict(), kind=type(scheduler).__name__,
                       lenient=True, tensor_file=False)
    try:
        rng = _rng_state(generators)
    except ValueError as e:
        raise ValueError(f"{RNG}.json: {e}") from None
    _write_encoded(folder, RNG, rng, kind="rng")
    if ema_state is not None:
        write_tensors(folder / EMA_FILE, ema_state)
    _write_json(folder / STATE_FILE, _state_json(step, state), "state")


def _fsync_dir(path: Path) -> None:
    try:
        fsync_file(path)
    except OSError:  # file systems that cannot sync a directory
        pass


def _sync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for fn in files:
            fsync_file(Path(dirpath) / fn)
        _fsync_dir(Path(dirpath))


def _remove_folder(folder: Path) -> None:
    """Delete a folder by renaming it to a temporary name first, so no half-deleted checkpoint remains."""
    aside = tmp_name(folder)
    os.replace(folder, aside)
    shutil.rmtree(aside, ignore_errors=True)


def _clean_leftovers(output_dir: Path) -> None:
    for entry in output_dir.iterdir():
        if entry.name.startswith("." + CHECKPOINT_PREFIX) and is_leftover(entry.name):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def _move_into_place(tmp: Path, final: Path) -> None:
    aside = None
    if final.exists() or final.is_symlink():
        aside = tmp_name(final)
        os.replace(final, aside)
    try:
        os.replace(tmp, final)
    except BaseException:
        if aside is not None:
            os.replace(aside, final)
        raise
    _fsync_dir(final.parent)
    if aside is not None:
        if aside.is_dir() and not aside.is_symlink():
            shutil.rmtree(aside, ignore_errors=True)
        else:
            aside.unlink(missing_ok=True)


def _prune(output_dir: Path, limit: int, keep: Path) -> None:
    found = list_checkpoints(output_dir)
    excess = len(found) - limit
    for folder in [p for p in found if p.name != keep.name][:max(0, excess)]:
        _remove_folder(folder)


def save_checkpoint(
    output_dir: str | Path,
    step: int,
    *,
    model: torch.nn.Module | Mapping[str, torch.Tensor],
    model_config: dict,
    exp_config: dict,
    tokenizer: Any = None,
    norm_stats: str | Path | dict | None = None,
    dataset_stats: Mapping[str, str | Path | dict] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    optimizer_state: Mapping[str, Any] | None = None,
    scheduler: Any = None,
    ema_state: dict[str, torch.Tensor] | None = None,
    state: dict | None = None,
    generators: list[np.random.Generator] | None = None,
    save_total_limit: int | None = None,
    trainer_state: bool = True,
) -> Path:
    """Write ``<output_dir>/checkpoint-<step:08d>`` atomically and return its path.

    ``model`` is an ``nn.Module``, unwrapped (no DDP ``module.`` prefix), or its state dict; ``model_config`` and
    ``exp_config`` are JSON-able dicts; ``tokenizer`` is anything with ``save_pretrained`` (a ``transformers``
    tokenizer; the FAST action tokenizer it carries, :mod:`dexvla.models.fast`, is written beside it as
    ``fast_tokenizer.json``); ``norm_stats`` a path to a ``norm_stats.json`` to copy or the dict to write;
    ``dataset_stats`` those of a run's further datasets: file name (``norm_stats.<name>.json``,
    :func:`~dexvla.data.stats.stats_file`) -> path or dict. With ``trainer_state`` (the default) ``trainer_state/``
    holds what resuming needs: ``optimizer`` (its ``state_dict()``, or ``optimizer_state`` when given: an FSDP run's
    whole state gathered by parameter name, :func:`dexvla.train.sharded.gather_optimizer_state`), ``scheduler`` (an
    ``LRScheduler``; parts of its state JSON cannot hold are dropped), the RNG states (python, numpy's global one
    and ``generators``, torch CPU and every CUDA device), ``ema_state`` and ``state.json`` (``step``, ``epoch``,
    ``samples_seen`` and any other JSON-able keys of ``state``). Without it (a weights-only save) those arguments
    are ignored. ``manifest.json`` (:func:`write_manifest`) is written last but the ``.complete`` marker: every
    file's size and sha256, which loaders check with :func:`check_manifest`.

    An existing checkpoint of the same step is replaced once the new one is complete. ``save_total_limit``
    N > 0 then deletes the oldest complete checkpoints so that at most N remain, never the one just
    written. Leftover temporary folders of interrupted saves are deleted first. Errors are ValueError /
    FileNotFoundError naming the file or argument at fault; nothing is left behind by a failed save."""
    step = _check_step(step)
    if save_total_limit is not None and (isinstance(save_total_limit, bool) or not isinstance(save_total_limit, int)
                                         or save_total_limit < 0):
        raise ValueError(f"save_total_limit must be None or an int >= 0, got {save_total_limit!r}")
    if tokenizer is not None and not hasattr(tokenizer, "save_pretrained"):
        raise ValueError(f"tokenizer: a {type(tokenizer).__name__} has no save_pretrained")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(output_dir)
    final = output_dir / checkpoint_name(step)
    tmp = tmp_name(final)
    tmp.mkdir()
    try:
        if tokenizer is not None:  # first, so that none of its files can stand in for ours
            tokenizer.save_pretrained(str(tmp))
            save_attached(tokenizer, tmp)  # the FAST action tokenizer it carries (fast_tokenizer.json), if any
        write_tensors(tmp / MODEL_FILE, _state_dict_of(model))
        _write_config(tmp / CONFIG_FILE, model_config, "model_config")
        _write_config(tmp / EXP_FILE, exp_config, "exp_config")
        if norm_stats is not None:
            _write_norm_stats(tmp / NORM_STATS_FILE, norm_stats)
        for name, stats in (dataset_stats or {}).items():
            if not fnmatch.fnmatchcase(name, DATASET_STATS_GLOB) or "/" in name:
                raise ValueError(f"dataset_stats: {name!r} is not a dataset's stats file name ({DATASET_STATS_GLOB})")
            _write_norm_stats(tmp / name, stats)
        if trainer_state:
            _write_trainer_state(tmp / TRAINER_STATE, step, optimizer=optimizer, optimizer_state=optimizer_state,
                                 scheduler=scheduler,
                                 ema_state=ema_state, state=state, generators=generators)
        write_manifest(tmp)  # last but the marker: it lists everything above
        _sync_tree(tmp)
        marker = tmp / COMPLETE_MARKER
        _write_json(marker, {"step": step, TRAINER_STATE: bool(trainer_state)}, "marker")
        fsync_file(marker)
        _fsync_dir(tmp)
        _move_into_place(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if save_total_limit:
        _prune(output_dir, save_total_limit, keep=final)
    return final


# ----------------------------------------------------------------------------------------------------------
# resuming


def has_optimizer_state(folder: str | Path) -> bool:
    """Whether checkpoint ``folder`` holds optimizer state to resume with (FSDP and weights-only saves do not)."""
    return (Path(folder) / TRAINER_STATE / f"{OPTIMIZER}.json").is_file()


def load_trainer_state(
    folder: str | Path,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    generators: list[np.random.Generator] | None = None,
    *,
    restore_rng: bool = True,
    load_optimizer: Callable[[Any], None] | None = None,
) -> dict:
    """Restore what :func:`save_checkpoint` wrote under ``folder/trainer_state`` and return ``state.json``.

    ``optimizer`` and ``scheduler`` (when given) get their saved state dicts (the optimizer's through
    ``load_optimizer(state)`` when given: :func:`dexvla.train.sharded.load_optimizer_state` takes an FSDP run's
    named form and shards it); with ``restore_rng`` the
    python, numpy (global and each of ``generators``, which must match the saved count), torch CPU and
    CUDA RNG states are restored. Everything is read and checked before anything is restored. The result
    is state.json's dict (``step``, ``epoch``, ``samples_seen``, extra keys) plus ``ema`` (name -> tensor,
    on the CPU) when EMA weights were saved."""
    folder = Path(folder)
    ts = folder / TRAINER_STATE
    if not is_complete(folder):
        raise CheckpointError(f"{folder}: incomplete checkpoint (no {COMPLETE_MARKER} marker, or files missing)")
    if not ts.is_dir():
        raise MissingCheckpointFile(f"{ts}: missing (a weights-only checkpoint cannot resume training)")
    state = read_json_file(ts, STATE_FILE)
    for key in ("step", "epoch", "samples_seen"):
        if key not in state:
            raise CheckpointError(f"{ts / STATE_FILE}: no {key!r} field")
    opt_state = sched_state = rng = None
    if optimizer is not None:
        opt_state = _read_encoded(ts, OPTIMIZER, kind=type(optimizer).__name__)
    if scheduler is not None:
        sched_state = _read_encoded(ts, SCHEDULER, kind=type(scheduler).__name__)
    if restore_rng:
        rng = _read_encoded(ts, RNG, kind="rng")
        if not isinstance(rng, dict):
            raise CheckpointError(f"{ts / (RNG + '.json')}: expected an object")
        _check_generators(rng, generators, ts / f"{RNG}.json")
    ema = read_tensors(ts / EMA_FILE) if (ts / EMA_FILE).exists() else None

    if optimizer is not None:
        try:
            (load_optimizer or optimizer.load_state_dict)(opt_state)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"{ts / (OPTIMIZER + '.json')}: does not fit the optimizer: {one_line(e)}") from None
    if scheduler is not None:
        try:
            scheduler.load_state_dict(sched_state)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise CheckpointError(f"{ts / (SCHEDULER + '.json')}: does not fit the scheduler: {one_line(e)}") from None
    if rng is not None:
        _restore_rng(rng, generators, ts / f"{RNG}.json")
    if ema is not None:
        state["ema"] = ema
    return state
