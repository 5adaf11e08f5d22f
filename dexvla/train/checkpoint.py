"""Checkpoints: one folder per saved step, written atomically, read back with safetensors and JSON only.

Layout of ``<output_dir>/checkpoint-<step:08d>/``::

    model.safetensors        the model's state_dict (tied tensors stored once, aliases in the metadata)
    config.json              the model config
    exp.json                 the full experiment config
    norm_stats.json          normalization stats (when given)
    tokenizer files          whatever ``tokenizer.save_pretrained`` writes (when given)
    trainer_state/           only for resumable saves
        state.json           step, epoch, samples_seen and the caller's extra keys
        optimizer.json       optimizer state_dict without its tensors ...
        optimizer.safetensors  ... which live here under flat keys (``state.<param_id>.<name>``)
        scheduler.json       LR scheduler state_dict (its JSON-able parts)
        rng.json, rng.safetensors  python, numpy (global + given Generators), torch CPU and CUDA RNG states
        ema.safetensors      EMA weights (when given)
    manifest.json            every file above with its size and sha256 (see :func:`write_manifest`)
    .complete                written last: a folder without it is not a checkpoint

A save builds the folder under a hidden temporary sibling, fsyncs it and renames it into place, so a
crash never leaves an incomplete ``checkpoint-*`` folder; an older folder of the same step is replaced
only once the new one is whole. Readers skip temporary folders; the next save deletes them. One process
(rank 0) saves into an output dir at a time; this module knows nothing about process groups.

Loading for inference checks a folder first (:func:`check_manifest`: sizes always, sha256 on request;
:func:`refuse_custom_code`: no ``auto_map``). Every refusal of a checkpoint is a :class:`CheckpointError`
(a ValueError; :class:`MissingCheckpointFile` for a missing file is a FileNotFoundError as well), one line
that starts with the file at fault.

Values that JSON cannot hold as they are (tuples, dicts with int keys, numpy arrays, tensors) are
written as tagged objects ``{"__dexvla__": kind, ...}``; tensors go to the sibling safetensors file and
the JSON names their key.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import re
import shutil
import stat
from pathlib import Path, PurePosixPath
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from dexvla.data.fsio import fsync_file, is_leftover, tmp_name, write_atomic

CHECKPOINT_PREFIX = "checkpoint-"
STEP_DIGITS = 8
TRAINER_STATE = "trainer_state"
COMPLETE_MARKER = ".complete"
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
EXP_FILE = "exp.json"
NORM_STATS_FILE = "norm_stats.json"
STATE_FILE = "state.json"
EMA_FILE = "ema.safetensors"
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1
# files whose keys are token strings, not settings: never searched for ``auto_map``
VOCAB_FILES = ("tokenizer.json", "vocab.json", "added_tokens.json")
CUSTOM_CODE_KEY = "auto_map"

log = logging.getLogger("dexvla.checkpoint")

_NAME_RE = re.compile(re.escape(CHECKPOINT_PREFIX) + r"(\d+)")
_TAG = "__dexvla__"
_ALIASES_KEY = "dexvla.aliases"
_RESERVED_STATE_KEYS = ("ema",)


class CheckpointError(ValueError):
    """A checkpoint (or a model folder it names) that is refused: damaged, inconsistent, asking to run its
    own code, or holding weights in a format other than safetensors. The message is one line and starts
    with the file at fault."""


class MissingCheckpointFile(CheckpointError, FileNotFoundError):
    """A file a checkpoint must hold is not there."""


class _Unstorable(Exception):
    """A value the JSON codec cannot hold (raised inside the codec, turned into ValueError or a drop)."""


# ----------------------------------------------------------------------------------------------------------
# naming and discovery


def checkpoint_name(step: int) -> str:
    """The folder name of step ``step``: ``checkpoint-`` + the step zero-padded to 8 digits."""
    return f"{CHECKPOINT_PREFIX}{int(step):0{STEP_DIGITS}d}"


def checkpoint_step(folder: str | Path) -> int | None:
    """The step in a ``checkpoint-<step>`` folder name, or None for any other name."""
    m = _NAME_RE.fullmatch(Path(folder).name)
    return int(m.group(1)) if m else None


def is_complete(folder: str | Path) -> bool:
    """Whether ``folder`` is a finished checkpoint: its ``.complete`` marker was written, and it holds
    ``trainer_state/state.json`` or (weights-only saves) ``model.safetensors`` + ``config.json``."""
    folder = Path(folder)
    if not (folder / COMPLETE_MARKER).is_file():
        return False
    if (folder / TRAINER_STATE / STATE_FILE).is_file():
        return True
    return (folder / MODEL_FILE).is_file() and (folder / CONFIG_FILE).is_file()


def list_checkpoints(output_dir: str | Path) -> list[Path]:
    """The complete ``checkpoint-*`` folders directly under ``output_dir``, oldest step first.

    Temporary folders of unfinished saves and folders without the completion marker are left out;
    a missing ``output_dir`` gives an empty list."""
    output_dir = Path(output_dir)
    if not output_dir.is_dir():
        return []
    found = []
    for entry in output_dir.iterdir():
        step = checkpoint_step(entry)
        if step is not None and entry.is_dir() and is_complete(entry):
            found.append((step, entry))
    return [p for _, p in sorted(found)]


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    """The complete checkpoint with the highest step under ``output_dir``, or None if there is none."""
    found = list_checkpoints(output_dir)
    return found[-1] if found else None


# ----------------------------------------------------------------------------------------------------------
# JSON files


def read_json_file(folder: str | Path, name: str) -> dict:
    """The JSON object in ``folder/name``; FileNotFoundError or ValueError (one line, naming the file)
    when it is missing, is not valid JSON, or holds something other than an object."""
    path = Path(folder) / name
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissingCheckpointFile(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read: {_one_line(e)}") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{path}: invalid JSON: {_one_line(e)}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


def _write_json(path: Path, data: Any, what: str, *, strict: bool = True) -> None:
    """Write ``data`` as JSON (``strict``: standard JSON, no NaN/Infinity); a value JSON cannot hold is a
    ValueError naming the file and ``what`` was given."""
    try:
        text = json.dumps(data, indent=1 if strict else None, allow_nan=not strict)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path.name}: {what} is not JSON-serialisable: {_one_line(e)}") from None
    path.write_text(text + "\n", encoding="utf-8")


def _write_config(path: Path, data: Any, what: str) -> None:
    if not isinstance(data, Mapping):
        raise ValueError(f"{path.name}: {what} must be a dict, got {type(data).__name__}")
    _write_json(path, dict(data), what)


# ----------------------------------------------------------------------------------------------------------
# the manifest: what a checkpoint held when it was saved


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _saved_files(folder: Path) -> list[str]:
    """The files under ``folder`` (relative POSIX paths, sorted) that a manifest lists: all but the manifest
    itself, the completion marker and temporary files of unfinished writes."""
    found = []
    for dirpath, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if not is_leftover(d)]
        for fn in files:
            rel = (Path(dirpath) / fn).relative_to(folder).as_posix()
            if rel not in (MANIFEST_FILE, COMPLETE_MARKER) and not is_leftover(fn):
                found.append(rel)
    return sorted(found)


def write_manifest(folder: str | Path) -> Path:
    """Write ``folder/manifest.json``: the name (relative POSIX path), size and sha256 of every file in the
    checkpoint folder, and return its path. :func:`save_checkpoint` calls it last before the ``.complete``
    marker; call it by hand only to re-seal a checkpoint after editing it on purpose (the edit is then
    trusted as if it had been saved so).

    What it covers: every file of the folder at that moment, ``trainer_state/`` included (optimizer,
    scheduler, RNG, EMA weights): a checkpoint is checked whole, and a copy whose ``trainer_state/`` was
    deleted is refused like any other one missing files. FSDP runs save the same one folder (rank 0 writes
    the gathered full weights; the sharded optimizer state is not saved), so there are no per-rank shard
    files; a file of any other name the folder holds is listed like the rest. Not covered: the manifest
    itself, ``.complete`` and files added to the folder later (e.g. a twin evaluation's ``twin_eval/``):
    they are neither listed nor checked, except that the checkpoint's own files (weights, config.json,
    exp.json, norm_stats.json) must be listed where they exist."""
    folder = Path(folder)
    files = {}
    for rel in _saved_files(folder):
        path = folder / rel
        files[rel] = {"size": path.stat().st_size, "sha256": _sha256(path)}
    path = folder / MANIFEST_FILE
    write_atomic(path, json.dumps({"format": MANIFEST_FORMAT, "files": files}, indent=1) + "\n")
    return path


def _read_manifest(folder: Path) -> dict[str, tuple[int, str]]:
    """relative path -> (size, sha256) of ``folder/manifest.json``; CheckpointError if it is malformed."""
    path = folder / MANIFEST_FILE
    doc = read_json_file(folder, MANIFEST_FILE)
    if doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("files"), dict):
        raise CheckpointError(f"{path}: not a format-{MANIFEST_FORMAT} manifest (expected 'format' and 'files')")
    entries = {}
    for rel, entry in doc["files"].items():
        parts = PurePosixPath(rel).parts
        if not rel or PurePosixPath(rel).is_absolute() or ".." in parts or "\\" in rel:
            raise CheckpointError(f"{path}: {rel!r} is not a path inside the checkpoint")
        size = entry.get("size") if isinstance(entry, dict) else None
        digest = entry.get("sha256") if isinstance(entry, dict) else None
        if isinstance(size, bool) or not isinstance(size, int) or size < 0 or not isinstance(digest, str) \
                or not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise CheckpointError(f"{path}: the entry of {rel!r} needs a 'size' (bytes) and a 'sha256' (64 hex digits)")
        entries[rel] = (size, digest)
    return entries


def check_manifest(folder: str | Path, verify: bool = False) -> bool:
    """Check a checkpoint folder's files against its manifest before anything in it is loaded.

    Always: every listed file is there with the size recorded (a missing, truncated or grown file is a
    :class:`CheckpointError` naming it), and the checkpoint's own files are listed. With ``verify``, every
    listed file's sha256 as well (reads the whole folder). A folder without ``manifest.json`` (saved
    before checkpoints recorded one) passes with a logged warning, and is refused with ``verify``. Returns
    whether the folder had a manifest."""
    folder = Path(folder)
    path = folder / MANIFEST_FILE
    if not path.is_file():
        if verify:
            raise CheckpointError(f"{path}: missing, so the checkpoint cannot be verified (saved before checkpoints "
                                  f"recorded a manifest; dexvla.train.checkpoint.write_manifest seals one you trust)")
        log.warning("%s: no %s (saved before checkpoints recorded one): its files are not checked", folder,
                    MANIFEST_FILE)
        return False
    entries = _read_manifest(folder)
    for name in (MODEL_FILE, CONFIG_FILE, EXP_FILE, NORM_STATS_FILE):
        if name not in entries and (folder / name).exists():
            raise CheckpointError(f"{folder / name}: not in {MANIFEST_FILE} (added after the checkpoint was saved?)")
    for rel, (size, _) in entries.items():
        file = folder / rel
        try:
            st = file.stat()
        except FileNotFoundError:
            raise MissingCheckpointFile(f"{file}: missing ({MANIFEST_FILE} lists it)") from None
        if not stat.S_ISREG(st.st_mode):
            raise CheckpointError(f"{file}: not a file ({MANIFEST_FILE} lists a file of {size} bytes)")
        if st.st_size != size:
            how = "truncated" if st.st_size < size else "larger than saved"
            raise CheckpointError(f"{file}: {st.st_size} bytes, {MANIFEST_FILE} records {size} ({how}: the file "
                                  f"is damaged)")
    if verify:
        for rel, (_, digest) in entries.items():
            got = _sha256(folder / rel)
            if got != digest:
                raise CheckpointError(f"{folder / rel}: sha256 {got[:16]}... differs from {digest[:16]}... that "
                                      f"{MANIFEST_FILE} records (the file is damaged)")
    return True


# ----------------------------------------------------------------------------------------------------------
# custom code


def _find_key(value: Any, key: str, where: str = "") -> str | None:
    """The dotted path of the first dict entry named ``key`` anywhere in ``value``, or None."""
    if isinstance(value, dict):
        if key in value:
            return _join(where, key)
        items: Any = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        found = _find_key(v, key, _join(where, k))
        if found is not None:
            return found
    return None


def refuse_custom_code(folder: str | Path) -> None:
    """Raise :class:`CheckpointError` if a JSON file of ``folder`` (a checkpoint, or an HF model or tokenizer
    folder) names custom code: an ``auto_map`` entry at any depth of a config/tokenizer JSON file (the
    vocabularies in ``VOCAB_FILES``, whose keys are tokens, are not searched). ``transformers`` would import
    the Python files it names; dexvla never runs a checkpoint's code, so such a folder is refused before
    anything in it is read by ``transformers``."""
    folder = Path(folder)
    for path in sorted(folder.glob("*.json")):
        if path.name in VOCAB_FILES or path.name == MANIFEST_FILE or not path.is_file():
            continue
        found = _find_key(read_json_file(folder, path.name), CUSTOM_CODE_KEY)
        if found is not None:
            raise CheckpointError(f"{path}: names custom code ({found}); dexvla never runs a checkpoint's or a model "
                                  f"folder's Python: refused")


# ----------------------------------------------------------------------------------------------------------
# the codec for state dicts (JSON + tensors)


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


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
        return {_TAG: "tuple", "items": [_encode(v, _join(path, i), tensors, dropped) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, _join(path, i), tensors, dropped) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        plain = all(isinstance(k, str) for k in value) and _TAG not in value
        if not plain and not all(k is None or isinstance(k, (bool, int, float, str)) for k in value):
            raise _Unstorable(f"{path or 'value'} has keys that are not str/int/float/bool/None")
        items = []
        for k, v in value.items():
            try:
                items.append((k, _encode(v, _join(path, k), tensors, dropped)))
            except _Unstorable:
                if dropped is None:
                    raise
                dropped.append(_join(path, k))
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
        _write_tensors(folder / f"{stem}.safetensors", tensors)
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
    tensors = _read_tensors(tensor_path) if tensor_path.exists() else {}
    try:
        return _decode(doc["value"], tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: malformed entry: {_one_line(e)}") from None


# ----------------------------------------------------------------------------------------------------------
# safetensors files


def _view_identity(t: torch.Tensor) -> tuple | None:
    """What makes two tensors the same view of the same memory; None for ones that share nothing."""
    if t.numel() == 0 or t.device.type == "meta":
        return None
    ptr = t.untyped_storage().data_ptr()
    if ptr == 0:
        return None
    return (t.device, ptr, t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)


def _write_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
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
        metadata[_ALIASES_KEY] = json.dumps(aliases, sort_keys=True)
    save_file(kept, str(path), metadata=metadata)


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file on the CPU, aliases (tied names) pointing at the same tensor."""
    if not path.is_file():
        raise MissingCheckpointFile(f"{path}: missing")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file: {_one_line(e)}") from None
    if _ALIASES_KEY in metadata:
        try:
            aliases = json.loads(metadata[_ALIASES_KEY])
            for alias, target in aliases.items():
                tensors[alias] = tensors[target]
        except (json.JSONDecodeError, AttributeError, KeyError, TypeError) as e:
            raise CheckpointError(f"{path}: bad alias table in the metadata: {_one_line(e)}") from None
    return tensors


# ----------------------------------------------------------------------------------------------------------
# model weights


def _state_dict_of(model: torch.nn.Module | Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
    if isinstance(model, torch.nn.Module):
        return model.state_dict()
    if isinstance(model, Mapping):
        return model
    raise ValueError(f"{MODEL_FILE}: model must be an nn.Module or a state dict, got {type(model).__name__}")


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
    tensors = _read_tensors(path)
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
        raise CheckpointError(f"{path}: bad RNG state: {_one_line(e)}") from None
    for i, (g, s) in enumerate(zip(generators or [], saved)):
        try:
            _bit_generator(g, i).state = s
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: generators[{i}]: {_one_line(e)}") from None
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
                         scheduler: Any, ema_state: Mapping[str, torch.Tensor] | None,
                         state: Mapping[str, Any] | None, generators: Sequence[np.random.Generator] | None) -> None:
    folder.mkdir()
    if optimizer is not None:
        _write_encoded(folder, "optimizer", optimizer.state_dict(), kind=type(optimizer).__name__)
    if scheduler is not None:
        _write_encoded(folder, "scheduler", scheduler.state_dict(), kind=type(scheduler).__name__,
                       lenient=True, tensor_file=False)
    try:
        rng = _rng_state(generators)
    except ValueError as e:
        raise ValueError(f"rng.json: {e}") from None
    _write_encoded(folder, "rng", rng, kind="rng")
    if ema_state is not None:
        _write_tensors(folder / EMA_FILE, ema_state)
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
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    ema_state: dict[str, torch.Tensor] | None = None,
    state: dict | None = None,
    generators: list[np.random.Generator] | None = None,
    save_total_limit: int | None = None,
    trainer_state: bool = True,
) -> Path:
    """Write ``<output_dir>/checkpoint-<step:08d>`` atomically and return its path.

    ``model`` is an ``nn.Module``, unwrapped (no DDP ``module.`` prefix), or its state dict;
    ``model_config`` and ``exp_config`` are JSON-able dicts; ``tokenizer`` is anything with
    ``save_pretrained`` (a ``transformers`` tokenizer); ``norm_stats`` a path to a ``norm_stats.json``
    to copy or the dict to write. With ``trainer_state`` (the default) ``trainer_state/`` holds what
    resuming needs: ``optimizer``, ``scheduler`` (an ``LRScheduler``; parts of its state JSON cannot
    hold are dropped), the RNG states (python, numpy's global one and ``generators``, torch CPU and
    every CUDA device), ``ema_state`` and ``state.json`` (``step``, ``epoch``, ``samples_seen`` and
    any other JSON-able keys of ``state``). Without it (a weights-only save) those arguments are
    ignored. ``manifest.json`` (:func:`write_manifest`) is written last but the ``.complete`` marker: every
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
        _write_tensors(tmp / MODEL_FILE, _state_dict_of(model))
        _write_config(tmp / CONFIG_FILE, model_config, "model_config")
        _write_config(tmp / EXP_FILE, exp_config, "exp_config")
        if norm_stats is not None:
            _write_norm_stats(tmp / NORM_STATS_FILE, norm_stats)
        if trainer_state:
            _write_trainer_state(tmp / TRAINER_STATE, step, optimizer=optimizer, scheduler=scheduler,
                                 ema_state=ema_state, state=state, generators=generators)
        write_manifest(tmp)  # last but the marker: it lists everything above
        _sync_tree(tmp)
        marker = tmp / COMPLETE_MARKER
        _write_json(marker, {"step": step, "trainer_state": bool(trainer_state)}, "marker")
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


def load_trainer_state(
    folder: str | Path,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    generators: list[np.random.Generator] | None = None,
    *,
    restore_rng: bool = True,
) -> dict:
    """Restore what :func:`save_checkpoint` wrote under ``folder/trainer_state`` and return ``state.json``.

    ``optimizer`` and ``scheduler`` (when given) get their saved state dicts; with ``restore_rng`` the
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
        opt_state = _read_encoded(ts, "optimizer", kind=type(optimizer).__name__)
    if scheduler is not None:
        sched_state = _read_encoded(ts, "scheduler", kind=type(scheduler).__name__)
    if restore_rng:
        rng = _read_encoded(ts, "rng", kind="rng")
        if not isinstance(rng, dict):
            raise CheckpointError(f"{ts / 'rng.json'}: expected an object")
        _check_generators(rng, generators, ts / "rng.json")
    ema = _read_tensors(ts / EMA_FILE) if (ts / EMA_FILE).exists() else None

    if optimizer is not None:
        try:
            optimizer.load_state_dict(opt_state)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"{ts / 'optimizer.json'}: does not fit the optimizer: {_one_line(e)}") from None
    if scheduler is not None:
        try:
            scheduler.load_state_dict(sched_state)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise CheckpointError(f"{ts / 'scheduler.json'}: does not fit the scheduler: {_one_line(e)}") from None
    if rng is not None:
        _restore_rng(rng, generators, ts / "rng.json")
    if ema is not None:
        state["ema"] = ema
    return state


def _one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split()) or type(e).__name__
