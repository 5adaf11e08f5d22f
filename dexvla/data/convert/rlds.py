"""RLDS datasets (Open-X episodes as TensorFlow Datasets writes them) -> Dexdata, without TensorFlow.

    <dataset>/<version>/features.json                  the FeaturesDict in TFDS's JSON form: ``steps``, a Dataset of
                                                       step dicts (observation/<camera>, observation/state, action,
                                                       language_instruction, is_first, is_last, ...), and
                                                       episode-level features (episode_metadata/...)
    <dataset>/<version>/dataset_info.json              name, version, splits and their shard lengths (optional)
    <dataset>/<version>/<name>-<split>.tfrecord-00000-of-00004    TFRecords (``tfrecord.py``), one episode each

A record is a ``tf.train.Example`` (``tf_example.py``) whose ``steps/<path>`` features hold every step's values
back to back, as TFDS serializes a sequence: numeric tensors flattened (floats as float32, ints and bools as
int64), images and strings one byte string per step, tensors with encoding "bytes" or "zlib" one raw (or
zlib-compressed) byte string per step. A ``SequenceExample`` (episode features in the context, one Feature per
step in the feature lists) is read the same way. A record whose ``is_first`` is set on more steps than its
first holds several episodes, cut there.

Mapping (the command line's options): cameras are the ``Image`` features among the steps (``--camera
SRC[=NAME]`` picks and names them; default: every 8-bit image, named by its last key), the state is
``observation/state`` (``--state KEY[,KEY...]`` names others, concatenated in order), the action ``action``
(``--action``), the prompt ``language_instruction`` or ``observation/natural_language_instruction``
(``--prompt-key``). Keys are taken under ``steps/``, then under ``steps/observation/``, then at the episode
level. Other scalar step features (reward, discount, is_terminal, ...) become extra keys with ``/`` written
``.``; episode-level scalars go to the episode's record; everything else is listed in the report as skipped.
RLDS records no frame rate: ``fps`` is given (default 10). Errors name the file, and the record (from 0).
"""

from __future__ import annotations

import io
import json
import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import av
import numpy as np
from tqdm import tqdm

from ..errors import DexdataError
from ..meta import CameraSpec, DatasetMeta, VideoSettings, read_json
from ..video import read_image
from ..writer import DexdataWriter
from .tf_example import Feature, parse_record
from .tfrecord import read_records

FEATURES_FILE = "features.json"
INFO_FILE = "dataset_info.json"
STEPS = "steps/"
DEFAULT_FPS = 10.0
DEFAULT_STATE = ("observation/state",)
DEFAULT_ACTION = ("action",)
PROMPT_KEYS = ("language_instruction", "observation/natural_language_instruction", "observation/language_instruction")
MARKERS = ("is_first", "is_last")  # episode boundaries, not copied as extra keys
_SHARD_RE = re.compile(r"-(\d+)-of-(\d+)$")


@dataclass(frozen=True)
class Leaf:
    """One feature of features.json: its key as serialized (``steps/observation/image``), what it is
    (image | tensor | text | other), dtype, per-step shape (-1: unknown) and encoding (images: png, jpeg ...;
    tensors: none, bytes, zlib)."""

    path: str
    kind: str
    dtype: str = ""
    shape: tuple[int, ...] = ()
    encoding: str = ""
    nested: bool = False  # inside a sequence inside the steps: not a per-step value

    @property
    def in_steps(self) -> bool:
        return self.path.startswith(STEPS) and not self.nested

    @property
    def key(self) -> str:
        """The path under steps/ (the episode-level path otherwise)."""
        return self.path.removeprefix(STEPS)

    @property
    def size(self) -> int | None:
        return math.prod(self.shape) if all(d >= 0 for d in self.shape) else None

    def describe(self) -> str:
        return f"{self.key} {list(self.shape)} {self.dtype}".rstrip()


@dataclass
class RldsReport:
    name: str = ""
    split: str = ""
    episodes: int = 0
    frames: int = 0
    cameras: dict[str, str] = field(default_factory=dict)  # Dexdata camera -> RLDS key
    state: list[str] = field(default_factory=list)
    action: list[str] = field(default_factory=list)
    prompt: str | None = None
    extras: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- features.json

def _dims(node: dict[str, Any], where: Path, path: str) -> tuple[int, ...]:
    dims = (node.get("shape") or {}).get("dimensions", [])
    try:
        return tuple(int(d) for d in dims)
    except (TypeError, ValueError):
        raise DexdataError(where, f"{path}: shape dimensions must be integers, got {dims!r}") from None


def _walk(node: Any, path: str, depth: int, out: dict[str, Leaf], where: Path) -> None:
    if not isinstance(node, dict):
        raise DexdataError(where, f"{path or 'the root'}: a feature must be an object, got {json.dumps(node)[:60]}")
    nested = depth > 1 or (depth == 1 and not path.startswith(STEPS))
    if "featuresDict" in node:
        feats = (node["featuresDict"] or {}).get("features", {})
        if not isinstance(feats, dict):
            raise DexdataError(where, f"{path or 'the root'}: featuresDict.features must be an object")
        for name, child in feats.items():
            _walk(child, f"{path}/{name}" if path else name, depth, out, where)
    elif "sequence" in node:
        _walk((node["sequence"] or {}).get("feature"), path, depth + 1, out, where)
    elif "image" in node:
        img = node["image"] or {}
        out[path] = Leaf(path, "image", img.get("dtype", "uint8"), _dims(img, where, path),
                         img.get("encodingFormat", "png"), nested)
    elif "tensor" in node:
        t = node["tensor"] or {}
        dtype = t.get("dtype", "float32")
        if dtype == "string":  # a string tensor is serialized as text is (one bytes per value)
            out[path] = Leaf(path, "text", "string", _dims(t, where, path), "", nested)
        else:
            out[path] = Leaf(path, "tensor", dtype, _dims(t, where, path), t.get("encoding", "none"), nested)
    elif "text" in node:
        out[path] = Leaf(path, "text", "string", (), "", nested)
    elif "classLabel" in node:
        out[path] = Leaf(path, "tensor", "int64", (), "none", nested)
    else:
        out[path] = Leaf(path, "other", nested=nested)


def read_features(path: Path) -> dict[str, Leaf]:
    """Every leaf feature of a features.json, by serialized key."""
    leaves: dict[str, Leaf] = {}
    _walk(read_json(path, "the feature description"), "", 0, leaves, path)
    if not any(leaf.in_steps for leaf in leaves.values()):
        raise DexdataError(path, "declares no steps: not the RLDS layout (a 'steps' sequence of step features)")
    return leaves


# ---------------------------------------------------------------------------------------------- the mapping

@dataclass
class _Mapping:
    cameras: dict[str, Leaf]  # Dexdata name -> image leaf
    state: list[Leaf]
    action: list[Leaf]
    prompt: Leaf | None
    extras: dict[str, Leaf]  # Dexdata extra key -> scalar step leaf
    episode: list[Leaf]  # episode-level scalars, for the episode record
    skipped: list[str]


def _find(leaves: dict[str, Leaf], key: str) -> Leaf | None:
    for path in (STEPS + key, STEPS + "observation/" + key, key):
        leaf = leaves.get(path)
        if leaf is not None and not leaf.nested:
            return leaf
    return None


def _below(leaves: dict[str, Leaf], key: str) -> list[Leaf]:
    """The leaves inside a dict named ``key`` (under steps/ or steps/observation/)."""
    for base in (STEPS + key + "/", STEPS + "observation/" + key + "/"):
        found = [leaf for p, leaf in leaves.items() if p.startswith(base) and not leaf.nested]
        if found:
            return found
    return []


def _vector(leaves: dict[str, Leaf], keys: list[str], option: str, where: Path) -> list[Leaf]:
    out = []
    for key in keys:
        leaf = _find(leaves, key)
        if leaf is None:
            parts = _below(leaves, key)
            if parts:
                raise DexdataError(where, f"{key!r} is a dict of {', '.join(p.describe() for p in parts)}: name "
                                          f"the parts to concatenate with {option} KEY,KEY,...")
            tensors = [lf.describe() for lf in leaves.values()
                       if lf.in_steps and lf.kind == "tensor" and lf.dtype not in ("string",)]
            raise DexdataError(where, f"no step feature {key!r} ({option}); the steps' tensors are "
                                      f"{', '.join(tensors) or 'none'}")
        if leaf.kind != "tensor" or not leaf.in_steps or leaf.dtype == "string" or leaf.size is None \
                or len(leaf.shape) > 1:
            raise DexdataError(where, f"{option} {key!r} is {leaf.describe()} ({leaf.kind}): it must be a per-step "
                                      f"numeric scalar or vector of known size")
        out.append(leaf)
    return out


def _names(parts: list[Leaf]) -> list[str] | None:
    """Per-value names of a vector concatenated from several features (None for one feature: no names known)."""
    if len(parts) < 2:
        return None
    out = []
    for leaf in parts:
        base = leaf.key.rsplit("/", 1)[-1]
        n = leaf.size or 0
        out += [base] if n == 1 else [f"{base}_{i}" for i in range(n)]
    return out if len(set(out)) == len(out) else [f"{leaf.key}_{i}" for leaf in parts for i in range(leaf.size or 0)]


def _mapping(leaves: dict[str, Leaf], where: Path, cameras: list[tuple[str, str | None]] | None,
             state: list[str] | None, action: list[str] | None, prompt_key: str | None) -> _Mapping:
    skipped: list[str] = []
    cams: dict[str, Leaf] = {}
    if cameras:
        for src, name in cameras:
            leaf = _find(leaves, src)
            if leaf is None or leaf.kind != "image" or not leaf.in_steps:
                images = [lf.key for lf in leaves.values() if lf.kind == "image" and lf.in_steps]
                raise DexdataError(where, f"no step image {src!r} (--camera); the steps' images are "
                                          f"{', '.join(images) or 'none'}")
            cams[name or leaf.key.rsplit("/", 1)[-1]] = leaf
    else:
        for leaf in leaves.values():
            if leaf.kind == "image" and leaf.in_steps:
                if leaf.dtype != "uint8":
                    skipped.append(f"{leaf.key} ({leaf.dtype} image: not a camera view)")
                    continue
                name = leaf.key.rsplit("/", 1)[-1]
                if name in cams:
                    raise DexdataError(where, f"two images are called {name!r} ({cams[name].key}, {leaf.key}): "
                                              f"name them with --camera SRC=NAME")
                cams[name] = leaf
    for name, leaf in cams.items():
        if leaf.dtype != "uint8":
            raise DexdataError(where, f"camera {name}: {leaf.describe()} is not an 8-bit image")
        if "/" in name or not name or name.startswith(".") or name.endswith("_depth"):
            raise DexdataError(where, f"camera name {name!r} cannot be a Dexdata camera (no '/', no leading '.', "
                                      f"no '_depth' ending): rename it with --camera SRC=NAME")
    st = _vector(leaves, list(state or DEFAULT_STATE), "--state", where)
    ac = _vector(leaves, list(action or DEFAULT_ACTION), "--action", where)
    prompt: Leaf | None = None
    if prompt_key is not None:
        prompt = _find(leaves, prompt_key)
        if prompt is None or prompt.kind != "text" or prompt.size != 1:
            texts = [lf.path for lf in leaves.values() if lf.kind == "text" and not lf.nested]
            raise DexdataError(where, f"no text feature {prompt_key!r} (--prompt-key); the text features are "
                                      f"{', '.join(texts) or 'none'}")
    else:
        prompt = next((lf for k in PROMPT_KEYS if (lf := _find(leaves, k)) is not None and lf.kind == "text"), None)
        if prompt is None:
            skipped.append("a language instruction (none found: prompts are empty; --prompt-key names one)")
    used = {lf.path for lf in [*cams.values(), *st, *ac, *([prompt] if prompt else [])]}
    extras: dict[str, Leaf] = {}
    episode: list[Leaf] = []
    for leaf in leaves.values():
        if leaf.path in used or leaf.key in MARKERS:
            continue
        scalar = leaf.size == 1 and leaf.kind in ("text", "tensor")
        if leaf.in_steps and scalar:
            extras[leaf.key.replace("/", ".")] = leaf
        elif not leaf.path.startswith(STEPS) and not leaf.nested and scalar:
            episode.append(leaf)
        else:
            skipped.append(f"{leaf.describe()} ({leaf.kind})")
    return _Mapping(cams, st, ac, prompt, extras, episode, skipped)


# ---------------------------------------------------------------------------------------------- records

def _flatten(ctx: dict[str, Feature], lists: dict[str, list[Feature]] | None) -> dict[str, Feature]:
    """A SequenceExample's feature lists folded into one Feature per key (as an Example holds them)."""
    if lists is None:
        return ctx
    out = dict(ctx)
    for key, steps in lists.items():
        kinds = {f.kind for f in steps if f.kind is not None}
        if len(kinds) > 1:
            raise ValueError(f"feature list {key!r} mixes {sorted(kinds)}")
        kind = kinds.pop() if kinds else None
        if kind == "bytes" or kind is None:
            values: Any = [v for f in steps for v in f.values]
        else:
            values = np.concatenate([np.asarray(f.values) for f in steps if f.kind is not None])
        out[key if key.startswith(STEPS) else STEPS + key] = Feature(kind, values)
    return out


class _Record:
    """One record's features, decoded on demand; errors name the file and the record."""

    def __init__(self, feats: dict[str, Feature], path: Path, index: int):
        self.feats, self.path, self.index = feats, path, index

    def error(self, message: str) -> DexdataError:
        return DexdataError(self.path, f"record {self.index}: {message}")

    def feature(self, leaf: Leaf) -> Feature:
        feat = self.feats.get(leaf.path)
        if feat is None:
            raise self.error(f"no feature {leaf.path!r} (features.json declares it)")
        return feat

    def steps(self, leaves: list[Leaf]) -> int:
        """The number of steps, which every leaf must agree on."""
        n: int | None = None
        for leaf in leaves:
            feat = self.feature(leaf)
            per = 1 if leaf.kind in ("image", "text") or leaf.encoding in ("bytes", "zlib") else (leaf.size or 1)
            if len(feat) % per:
                raise self.error(f"{leaf.path} holds {len(feat)} values, not a multiple of its {per} per step")
            k = len(feat) // per
            if n is not None and k != n:
                raise self.error(f"{leaf.path} holds {k} steps, {leaves[0].path} {n}")
            n = k
        return n or 0

    def tensor(self, leaf: Leaf, n: int) -> np.ndarray:
        """A numeric step tensor as (n, size) in its declared dtype."""
        feat = self.feature(leaf)
        dtype = np.dtype(leaf.dtype)
        size = leaf.size or 1
        try:
            if leaf.encoding in ("bytes", "zlib"):
                if feat.kind != "bytes":
                    raise self.error(f"{leaf.path} is {leaf.encoding}-encoded but holds a {feat.kind} list")
                raw = [zlib.decompress(b) if leaf.encoding == "zlib" else b for b in feat.values]  # type: ignore[arg-type]
                return np.stack([np.frombuffer(b, dtype=dtype.newbyteorder("<")).reshape(size) for b in raw])
            if feat.kind not in ("float", "int64"):
                raise self.error(f"{leaf.path} is a {leaf.dtype} tensor but holds a {feat.kind} list")
            arr = np.asarray(feat.values).reshape(n, size)
            return arr != 0 if dtype == np.bool_ else arr.astype(dtype)
        except (ValueError, zlib.error) as e:
            raise self.error(f"{leaf.path}: {e}") from None

    def texts(self, leaf: Leaf) -> list[str]:
        feat = self.feature(leaf)
        if feat.kind not in ("bytes", None):
            raise self.error(f"{leaf.path} is text but holds a {feat.kind} list")
        try:
            return [bytes(b).decode("utf-8") for b in feat.values]
        except UnicodeDecodeError as e:
            raise self.error(f"{leaf.path}: not UTF-8 text: {e}") from None

    def image(self, leaf: Leaf, t: int) -> np.ndarray:
        feat = self.feature(leaf)
        if feat.kind != "bytes":
            raise self.error(f"{leaf.path} is an image but holds a {feat.kind} list")
        try:
            return read_image(io.BytesIO(feat.values[t]))  # type: ignore[arg-type]
        except (av.error.FFmpegError, ValueError) as e:
            raise self.error(f"{leaf.path}: step {t} is not a readable {leaf.encoding} image: {e}") from None


def _scalar(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


# ---------------------------------------------------------------------------------------------- files

def _dataset_dir(src: Path) -> Path:
    if not src.is_dir():
        raise DexdataError(src, "no such folder")
    if (src / FEATURES_FILE).exists():
        return src
    versions = sorted(p for p in src.iterdir() if p.is_dir() and (p / FEATURES_FILE).exists())
    if len(versions) == 1:
        return versions[0]
    if versions:
        raise DexdataError(src, f"holds versions {', '.join(p.name for p in versions)}: convert one of them")
    if any(".tfrecord" in p.name for p in src.iterdir()):
        raise DexdataError(src / FEATURES_FILE, "missing: the RLDS layout describes its features there (TFDS "
                                                "writes it beside the shards)")
    raise DexdataError(src, f"not an RLDS dataset: no {FEATURES_FILE} and no .tfrecord files")


def _shard_order(path: Path) -> tuple:
    m = _SHARD_RE.search(path.name)
    return (path.name[: m.start()], int(m.group(1))) if m else (path.name, -1)


def _shards(root: Path, info: dict[str, Any] | None, split: str) -> tuple[list[Path], list[int] | None]:
    """The split's TFRecord files in shard order, and the record count of each if dataset_info.json gives them."""
    files = sorted((p for p in root.iterdir() if p.is_file() and ".tfrecord" in p.name), key=_shard_order)
    lengths = None
    splits = info.get("splits") if isinstance(info, dict) else None
    if isinstance(splits, list) and splits:
        by_name = {s.get("name"): s for s in splits if isinstance(s, dict)}
        if split not in by_name:
            raise DexdataError(root / INFO_FILE, f"has no split {split!r}; its splits are "
                                                 f"{', '.join(map(str, by_name))} (--split)")
        raw = by_name[split].get("shardLengths")
        if isinstance(raw, list):
            try:
                lengths = [int(x) for x in raw]
            except (TypeError, ValueError):
                raise DexdataError(root / INFO_FILE, f"split {split}: shardLengths must be integers") from None
    mine = [p for p in files if f"-{split}.tfrecord" in p.name]
    if mine or lengths is not None:
        files = mine
    if not files:
        raise DexdataError(root, f"holds no .tfrecord files of split {split!r}")
    if lengths is not None and len(lengths) != len(files):
        raise DexdataError(root / INFO_FILE, f"split {split} lists {len(lengths)} shards, the folder holds "
                                             f"{len(files)} of them")
    return files, lengths


def _episodes(path: Path, expected: int | None) -> Iterator[_Record]:
    count = 0
    for i, data in enumerate(read_records(path)):
        try:
            ctx, lists = parse_record(data)
            feats = _flatten(ctx, lists)
        except (ValueError, UnicodeDecodeError) as e:
            raise DexdataError(path, f"record {i}: not a tf.train.Example or SequenceExample: {e}") from None
        count += 1
        yield _Record(feats, path, i)
    if expected is not None and count != expected:
        raise DexdataError(path, f"holds {count} records, dataset_info.json says {expected}")


# ---------------------------------------------------------------------------------------------- conversion

def convert_rlds(src: str | Path, dst: str | Path, *, fps: float = DEFAULT_FPS,
                 cameras: list[tuple[str, str | None]] | None = None, state: list[str] | None = None,
                 action: list[str] | None = None, prompt_key: str | None = None, split: str = "train",
                 episodes: list[int] | None = None, video: VideoSettings | None = None,
                 progress: bool = True) -> RldsReport:
    """Convert the RLDS dataset at ``src`` (a version folder, or a dataset folder holding one) to Dexdata at
    ``dst``. ``cameras``: (RLDS key, Dexdata name or None) pairs; ``state``/``action``: keys concatenated in
    order; ``episodes``: indices in shard order (default: all)."""
    root = _dataset_dir(Path(src))
    leaves = read_features(root / FEATURES_FILE)
    info = read_json(root / INFO_FILE, "dataset info") if (root / INFO_FILE).exists() else None
    m = _mapping(leaves, root / FEATURES_FILE, cameras, state, action, prompt_key)
    files, lengths = _shards(root, info, split)
    name = str(info.get("name") or root.parent.name) if isinstance(info, dict) else root.parent.name
    rep = RldsReport(name=name, split=split, cameras={k: lf.key for k, lf in m.cameras.items()},
                     state=[lf.key for lf in m.state], action=[lf.key for lf in m.action],
                     prompt=m.prompt.path.removeprefix(STEPS) if m.prompt else None, extras=list(m.extras),
                     skipped=m.skipped)
    state_names, action_names = _names(m.state), _names(m.action)
    source = {"format": "rlds", "name": name, "version": info.get("version") if isinstance(info, dict) else None,
              "split": split, "path": str(root)}
    wanted = set(episodes) if episodes is not None else None
    writer: DexdataWriter | None = None
    markers = [lf for k in MARKERS if (lf := leaves.get(STEPS + k)) is not None and lf.kind == "tensor"]
    step_leaves = [*m.cameras.values(), *m.state, *m.action, *m.extras.values(), *markers,
                   *([m.prompt] if m.prompt and m.prompt.in_steps else [])]
    bar = tqdm(total=sum(lengths) if lengths else None, desc="records", unit="rec", disable=not progress, leave=False)
    k = 0  # episodes seen
    try:
        for f, path in enumerate(files):
            for rec in _episodes(path, lengths[f] if lengths else None):
                bar.update()
                n = rec.steps(step_leaves)
                starts = [0]
                first = next((lf for lf in markers if lf.key == "is_first"), None)
                if first is not None and n:
                    starts = sorted({0, *np.flatnonzero(rec.tensor(first, n)[:, 0]).tolist()})
                for a, b in zip(starts, [*starts[1:], n]):
                    if wanted is None or k in wanted:
                        if writer is None:
                            writer = _open_writer(dst, rec, m, a, fps, state_names, action_names, video, source)
                        _write_episode(writer, rec, m, n, a, b, f"ep_{k:06d}",
                                       {"file": path.name, "record": rec.index, "steps": [a, b]}, rep)
                    k += 1
                if wanted is not None and k > max(wanted):
                    break
            if wanted is not None and k > max(wanted):
                break
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    if wanted is not None and k <= max(wanted):
        missing = sorted(i for i in wanted if i >= k)
        raise DexdataError(root, f"no episode {', '.join(map(str, missing))} (split {split} has {k})")
    if writer is None:
        raise DexdataError(root, f"split {split} holds no episodes")
    return rep


def _open_writer(dst: str | Path, rec: _Record, m: _Mapping, a: int, fps: float, state_names: list[str] | None,
                 action_names: list[str] | None, video: VideoSettings | None, source: dict[str, Any]) -> DexdataWriter:
    """The dataset's writer; camera sizes come from features.json, or from the first episode's first images
    where it leaves them unknown."""
    cams = []
    for name, leaf in m.cameras.items():
        h, w = (leaf.shape[:2] if len(leaf.shape) >= 2 else (-1, -1))
        if h < 0 or w < 0:
            h, w = rec.image(leaf, a).shape[:2]
        cams.append(CameraSpec(name, int(h), int(w)))
    meta = DatasetMeta(fps=fps, cameras=cams, state_dim=sum(lf.size or 0 for lf in m.state),
                       action_dim=sum(lf.size or 0 for lf in m.action), state_names=state_names,
                       action_names=action_names, video=video or VideoSettings(), extra={"source": source})
    return DexdataWriter(dst, meta)


def _write_episode(writer: DexdataWriter, rec: _Record, m: _Mapping, n: int, a: int, b: int, name: str,
                   where: dict[str, Any], rep: RldsReport) -> None:
    state = np.concatenate([rec.tensor(lf, n) for lf in m.state], axis=1)[a:b]
    action = np.concatenate([rec.tensor(lf, n) for lf in m.action], axis=1)[a:b]
    extras: dict[str, list] = {}
    for key, leaf in m.extras.items():
        extras[key] = rec.texts(leaf)[a:b] if leaf.kind == "text" else rec.tensor(leaf, n)[a:b, 0].tolist()
    prompts: list[str] = [""] * (b - a)
    if m.prompt is not None:
        texts = rec.texts(m.prompt)
        prompts = texts[a:b] if m.prompt.in_steps else [texts[0] if texts else ""] * (b - a)
    record: dict[str, Any] = {"rlds": where}
    for leaf in m.episode:
        feat = rec.feats.get(leaf.path)
        if feat is not None and len(feat) == 1:
            record[leaf.path] = rec.texts(leaf)[0] if leaf.kind == "text" else _scalar(rec.tensor(leaf, 1)[0, 0])
    cams = writer.meta.cameras
    with writer.episode(name=name, meta=record) as ep:
        for t in range(a, b):
            images = {}
            for cam in cams:
                img = rec.image(m.cameras[cam.name], t)
                if img.shape[:2] != (cam.height, cam.width):
                    raise rec.error(f"{m.cameras[cam.name].path}: step {t} is {img.shape[1]}x{img.shape[0]}, the "
                                    f"camera {cam.name} {cam.width}x{cam.height}")
                images[cam.name] = img
            ep.add_frame(images=images, state=state[t - a], action=action[t - a], prompt=prompts[t - a],
                         **{k: v[t - a] for k, v in extras.items()})
    rep.episodes += 1
    rep.frames += b - a
