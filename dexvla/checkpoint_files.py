"""The files of a checkpoint folder, torch-free: their names, how a folder is found and recognized as
finished, the manifest that seals its files, the refusal of custom code, and :class:`CheckpointError`.

Layout of ``<output_dir>/checkpoint-<step:08d>/`` (written by :func:`dexvla.train.checkpoint.save_checkpoint`,
read by :func:`dexvla.policies.checkpoint.read_checkpoint`)::

    model.safetensors        the model's weights (MODEL_FILE)
    config.json              the model config: policy, model section, tower architecture (CONFIG_FILE)
    exp.json                 the Exp that trained it, its other sections and the dataset info (EXP_FILE)
    norm_stats.json          normalization stats (NORM_STATS_FILE; of the first dataset when it trained on several)
    norm_stats.<name>.json   the stats of each further dataset (data.stats.stats_file)
    tokenizer files          whatever ``tokenizer.save_pretrained`` writes
    trainer_state/           resumable saves only (TRAINER_STATE): state.json, optimizer, scheduler, RNG,
                             ema.safetensors (EMA_FILE)
    manifest.json            every file above with its size and sha256 (MANIFEST_FILE, :func:`write_manifest`)
    .complete                written last: a folder without it is not a checkpoint (COMPLETE_MARKER)

Loading checks a folder first (:func:`check_manifest`: sizes always, sha256 on request;
:func:`refuse_custom_code`: no ``auto_map``). Every refusal of a checkpoint is a :class:`CheckpointError` (a
ValueError; :class:`MissingCheckpointFile` for a missing file is a FileNotFoundError as well), one line that
starts with the file at fault. Nothing here imports torch: ``dexvla serve --scripted`` and ``--mean-action``
load none.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import stat
from pathlib import Path, PurePosixPath
from typing import Any

from .data.fsio import is_leftover, write_atomic
from .data.stats import DATASET_STATS_GLOB, NORM_STATS_FILE  # a checkpoint's copies have the dataset files' names

CHECKPOINT_PREFIX = "checkpoint-"
STEP_DIGITS = 8
TRAINER_STATE = "trainer_state"
COMPLETE_MARKER = ".complete"
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
EXP_FILE = "exp.json"
STATE_FILE = "state.json"
EMA_FILE = "ema.safetensors"
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1
OWN_FILES = (MODEL_FILE, CONFIG_FILE, EXP_FILE, NORM_STATS_FILE)  # what a manifest must list where it exists
# files whose keys are token strings, not settings: never searched for ``auto_map``
VOCAB_FILES = ("tokenizer.json", "vocab.json", "added_tokens.json")
CUSTOM_CODE_KEY = "auto_map"

log = logging.getLogger("dexvla.checkpoint")

_NAME_RE = re.compile(re.escape(CHECKPOINT_PREFIX) + r"(\d+)")


class CheckpointError(ValueError):
    """A checkpoint (or a model folder it names) that is refused: damaged, inconsistent, asking to run its
    own code, or holding weights in a format other than safetensors. The message is one line and starts
    with the file at fault."""


class MissingCheckpointFile(CheckpointError, FileNotFoundError):
    """A file a checkpoint must hold is not there."""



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
        raise CheckpointError(f"{path}: cannot read: {one_line(e)}") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{path}: invalid JSON: {one_line(e)}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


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
    exp.json, norm_stats.json and norm_stats.<name>.json) must be listed where they exist."""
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
                                  f"recorded a manifest; dexvla.checkpoint_files.write_manifest seals one you trust)")
        log.warning("%s: no %s (saved before checkpoints recorded one): its files are not checked", folder,
                    MANIFEST_FILE)
        return False
    entries = _read_manifest(folder)
    for name in OWN_FILES + tuple(p.name for p in folder.glob(DATASET_STATS_GLOB)):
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
            return dotted(where, key)
        items: Any = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        found = _find_key(v, key, dotted(where, k))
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
# messages


def dotted(path: str, key: Any) -> str:
    """``path.key`` (``key`` alone at the top): where a value sits in nested JSON, for messages."""
    return f"{path}.{key}" if path else str(key)


def one_line(e: BaseException | str) -> str:
    """An exception's message on one line (its type's name when it has none)."""
    return " ".join(str(e).split()) or type(e).__name__
