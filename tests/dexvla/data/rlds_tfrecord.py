"""Write small RLDS datasets as TensorFlow Datasets lays them out (for the RLDS converter's tests).

Written here from the formats, sharing no code with the reader (dexvla.data.convert.tfrecord / tf_example):
the TFRecord framing with its masked CRC-32C (a table built bit by bit), the protobuf encoding of
``tf.train.Example`` / ``SequenceExample``, ``features.json`` in TFDS's JSON form and ``dataset_info.json``::

    <root>/features.json
    <root>/dataset_info.json
    <root>/<name>-<split>.tfrecord-00000-of-00002     one record per episode

An episode is a list of steps, each a dict of serialized-key-relative values: ``{"observation/image":
jpeg bytes, "observation/state": float32[7], "action": ..., "language_instruction": "pick", "is_first":
True, ...}``; ``episode`` values (``{"episode_metadata/file_path": "..."}``) go beside the steps.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import av
import numpy as np

PKG = "tensorflow_datasets.core.features."

# ---------------------------------------------------------------------------------------------- CRC-32C, framing


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked(data: bytes) -> int:
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def frame(data: bytes) -> bytes:
    """One TFRecord: length, masked CRC of the length, data, masked CRC of the data."""
    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", masked(head)) + data + struct.pack("<I", masked(data))


# ---------------------------------------------------------------------------------------------- protobuf

def varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # int64 fields: negative numbers as 10-byte two's complement
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def tag(number: int, wire: int) -> bytes:
    return varint(number << 3 | wire)


def delimited(number: int, payload: bytes) -> bytes:
    return tag(number, 2) + varint(len(payload)) + payload


def bytes_feature(values: list[bytes]) -> bytes:
    return delimited(1, b"".join(delimited(1, v) for v in values))


def float_feature(values: Any, packed: bool = True) -> bytes:
    vals = [float(v) for v in np.asarray(values, dtype=np.float32).reshape(-1)]
    if packed:
        return delimited(2, delimited(1, struct.pack(f"<{len(vals)}f", *vals)))
    return delimited(2, b"".join(tag(1, 5) + struct.pack("<f", v) for v in vals))


def int64_feature(values: Any, packed: bool = True) -> bytes:
    vals = [int(v) for v in np.asarray(values).reshape(-1)]
    if packed:
        return delimited(3, delimited(1, b"".join(varint(v) for v in vals)))
    return delimited(3, b"".join(tag(1, 0) + varint(v) for v in vals))


def features_message(feats: dict[str, bytes]) -> bytes:
    return b"".join(delimited(1, delimited(1, k.encode()) + delimited(2, v)) for k, v in feats.items())


def example(feats: dict[str, bytes]) -> bytes:
    return delimited(1, features_message(feats))


def sequence_example(context: dict[str, bytes], lists: dict[str, list[bytes]]) -> bytes:
    fl = b"".join(delimited(1, delimited(1, k.encode()) + delimited(2, b"".join(delimited(1, f) for f in feats)))
                  for k, feats in lists.items())
    return delimited(1, features_message(context)) + delimited(2, fl)


# ---------------------------------------------------------------------------------------------- images

def encode_jpeg(img: np.ndarray, quality: int = 3) -> bytes:
    """uint8 HxWx3 RGB -> JPEG file bytes (FFmpeg's MJPEG encoder)."""
    cc = av.CodecContext.create("mjpeg", "w")
    cc.width, cc.height, cc.pix_fmt = img.shape[1], img.shape[0], "yuvj420p"
    cc.options = {"qmin": str(quality), "qmax": str(quality)}
    vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
    vf = vf.reformat(format="yuvj420p")
    return b"".join(bytes(p) for p in [*cc.encode(vf), *cc.encode(None)])


def decode_image(data: bytes) -> np.ndarray:
    import io
    with av.open(io.BytesIO(data)) as c:
        return next(c.decode(video=0)).to_ndarray(format="rgb24")


# ---------------------------------------------------------------------------------------------- features.json

def tensor(dtype: str, shape: tuple[int, ...] = (), encoding: str = "none") -> dict:
    return {"pythonClassName": PKG + ("scalar.Scalar" if not shape else "tensor_feature.Tensor"),
            "tensor": {"shape": {"dimensions": [str(d) for d in shape]} if shape else {}, "dtype": dtype,
                       "encoding": encoding}}


def image(h: int, w: int, fmt: str = "png", dtype: str = "uint8", channels: int = 3) -> dict:
    return {"pythonClassName": PKG + "image_feature.Image",
            "image": {"shape": {"dimensions": [str(h), str(w), str(channels)]}, "dtype": dtype, "encodingFormat": fmt}}


def text() -> dict:
    return {"pythonClassName": PKG + "text_feature.Text", "text": {}}


def fdict(features: dict[str, dict]) -> dict:
    return {"pythonClassName": PKG + "features_dict.FeaturesDict", "featuresDict": {"features": features}}


def rlds_features(steps: dict[str, dict], episode: dict[str, dict] | None = None) -> dict:
    """The root FeaturesDict: ``steps`` (a Dataset of the nested dict that ``steps``' "a/b" keys describe) and
    episode-level features."""
    def nest(flat: dict[str, dict]) -> dict:
        tree: dict = {}
        for key, spec in flat.items():
            node = tree
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = spec

        def build(node: dict) -> dict:
            return fdict({k: (v if "pythonClassName" in v else build(v)) for k, v in node.items()})
        return build(tree)
    root = {"steps": {"pythonClassName": PKG + "dataset_feature.Dataset",
                      "sequence": {"feature": nest(steps), "length": "-1"}}}
    root.update(nest(episode or {})["featuresDict"]["features"])
    return fdict(root)


# ---------------------------------------------------------------------------------------------- the dataset

def _encode_values(spec: dict, values: list) -> bytes:
    """All steps' values of one feature, as TFDS serializes a sequence feature."""
    if "image" in spec or "text" in spec:
        return bytes_feature([v.encode() if isinstance(v, str) else v for v in values])
    t = spec["tensor"]
    if t.get("encoding") == "bytes":
        return bytes_feature([np.asarray(v, dtype=t["dtype"]).tobytes() for v in values])
    flat = np.concatenate([np.asarray(v).reshape(-1) for v in values]) if values else np.zeros(0)
    if t["dtype"].startswith("float"):
        return float_feature(flat)
    return int64_feature(flat.astype(np.int64))


def write_rlds(root: Path, splits: dict[str, list[list[list[dict]]]], steps: dict[str, dict],
               episode: dict[str, dict] | None = None, episode_values: list[dict] | None = None,
               name: str = "toy_dataset", sequence: bool = False, info: bool = True) -> Path:
    """Write ``splits`` ({split: [shard: [episode: [step dict]]]}) with the feature specs ``steps`` (serialized
    key under steps/ -> spec) and ``episode`` (episode-level key -> spec; ``episode_values`` in episode order
    across all splits). ``sequence`` writes SequenceExamples instead of Examples."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "features.json").write_text(json.dumps(rlds_features(steps, episode), indent=2))
    ep_values = iter(episode_values or [])
    info_splits = []
    for split, shards in splits.items():
        for i, shard in enumerate(shards):
            records = []
            for ep in shard:
                ev = next(ep_values, {})
                ctx = {k: _encode_values(episode[k], [v]) for k, v in ev.items()} if episode else {}
                if sequence:
                    lists = {f"steps/{k}": [_encode_values(spec, [s[k]]) for s in ep] for k, spec in steps.items()}
                    records.append(sequence_example(ctx, lists))
                else:
                    feats = {f"steps/{k}": _encode_values(spec, [s[k] for s in ep]) for k, spec in steps.items()}
                    records.append(example({**feats, **ctx}))
            path = root / f"{name}-{split}.tfrecord-{i:05d}-of-{len(shards):05d}"
            path.write_bytes(b"".join(frame(r) for r in records))
        info_splits.append({"name": split, "shardLengths": [str(len(s)) for s in shards],
                            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"})
    if info:
        (root / "dataset_info.json").write_text(json.dumps({"name": name, "version": "1.0.0", "fileFormat": "tfrecord",
                                                            "splits": info_splits}, indent=2))
    return root


def record_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset of the header, length of the data) of each record of a TFRecord file, for damaging one."""
    raw = path.read_bytes()
    out, pos = [], 0
    while pos < len(raw):
        (n,) = struct.unpack("<Q", raw[pos: pos + 8])
        out.append((pos, n))
        pos += 12 + n + 4
    return out
