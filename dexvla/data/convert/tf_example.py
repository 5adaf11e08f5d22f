"""``tf.train.Example`` and ``tf.train.SequenceExample`` records, decoded from protobuf's wire format by hand.

The messages (field numbers as in TensorFlow's example.proto / feature.proto)::

    Example         { Features features = 1; }
    SequenceExample { Features context = 1; FeatureLists feature_lists = 2; }
    Features        { map<string, Feature> feature = 1; }          a map entry: key = 1, value = 2
    FeatureLists    { map<string, FeatureList> feature_list = 1; }
    FeatureList     { repeated Feature feature = 1; }
    Feature         { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    BytesList       { repeated bytes value = 1; }
    FloatList       { repeated float value = 1; }
    Int64List       { repeated int64 value = 1; }

Wire types: 0 varint, 1 fixed64, 2 length-delimited, 5 fixed32. Repeated numbers may come packed (one
length-delimited field) or one field each; both are read. Unknown fields are skipped. A malformed message
raises ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5


@dataclass
class Feature:
    """One feature's values: ``kind`` is "bytes" (a list of bytes), "float" (float32 array), "int64" (int64
    array), or None for a feature with no list set."""

    kind: str | None
    values: list[bytes] | np.ndarray

    def __len__(self) -> int:
        return len(self.values)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("a varint runs past the end of its message")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
        if shift >= 70:
            raise ValueError("a varint is longer than 10 bytes")


def fields(buf: bytes | memoryview) -> Iterator[tuple[int, int, int | memoryview]]:
    """(field number, wire type, value) of each field of a message: an int for varints, the bytes otherwise."""
    buf = memoryview(buf)
    pos, end = 0, len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise ValueError("field number 0")
        if wire == _VARINT:
            value, pos = _varint(buf, pos)
            yield number, wire, value
            continue
        if wire == _BYTES:
            size, pos = _varint(buf, pos)
        elif wire == _FIXED64:
            size = 8
        elif wire == _FIXED32:
            size = 4
        else:
            raise ValueError(f"wire type {wire} (groups are not used by these messages)")
        if pos + size > end:
            raise ValueError(f"field {number} needs {size} bytes, {end - pos} are left")
        yield number, wire, buf[pos: pos + size]
        pos += size


def packed_varints(buf: bytes | memoryview) -> np.ndarray:
    """Back-to-back varints as int64 (two's complement, as int64 fields are), vectorised."""
    b = np.frombuffer(buf, dtype=np.uint8)
    if not len(b):
        return np.zeros(0, dtype=np.int64)
    ends = np.flatnonzero(b < 0x80)
    if not len(ends) or ends[-1] != len(b) - 1:
        raise ValueError("packed varints end in the middle of one")
    starts = np.concatenate([[0], ends[:-1] + 1])
    sizes = ends - starts + 1
    if sizes.max() > 10:
        raise ValueError("a varint is longer than 10 bytes")
    out = np.zeros(len(ends), dtype=np.uint64)
    for k in range(int(sizes.max())):
        has = sizes > k
        out[has] |= (b[starts[has] + k].astype(np.uint64) & np.uint64(0x7F)) << np.uint64(7 * k)
    return out.view(np.int64)


def _feature(buf: memoryview) -> Feature:
    kind: str | None = None
    parts: list = []
    for number, _wire, value in fields(buf):
        if number not in (1, 2, 3):
            continue
        new = {1: "bytes", 2: "float", 3: "int64"}[number]
        if kind is not None and kind != new:
            raise ValueError(f"a Feature holds both a {kind} and a {new} list")
        kind = new
        assert isinstance(value, memoryview)
        for n, w, v in fields(value):
            if n != 1:
                continue
            if kind == "bytes":
                if w != _BYTES:
                    raise ValueError(f"a BytesList value has wire type {w}")
                parts.append(bytes(v))  # type: ignore[arg-type]
            elif kind == "float":
                if w == _BYTES or w == _FIXED32:
                    if len(v) % 4:  # type: ignore[arg-type]
                        raise ValueError("packed floats are not a multiple of 4 bytes")
                    parts.append(np.frombuffer(v, dtype="<f4"))  # type: ignore[arg-type]
                else:
                    raise ValueError(f"a FloatList value has wire type {w}")
            elif w == _BYTES:
                parts.append(packed_varints(v))  # type: ignore[arg-type]
            elif w == _VARINT:
                parts.append(np.array([v], dtype=np.uint64).view(np.int64))
            else:
                raise ValueError(f"an Int64List value has wire type {w}")
    if kind == "bytes":
        return Feature(kind, parts)
    if kind == "float":
        return Feature(kind, np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32))
    if kind == "int64":
        return Feature(kind, np.concatenate(parts) if parts else np.zeros(0, np.int64))
    return Feature(None, [])


def _map(buf: memoryview) -> dict[str, memoryview]:
    """A protobuf map field 1 of ``buf``: its entries' key (field 1) -> value bytes (field 2)."""
    out: dict[str, memoryview] = {}
    for number, wire, entry in fields(buf):
        if number != 1:
            continue
        if wire != _BYTES:
            raise ValueError(f"a map entry has wire type {wire}")
        key, value = None, memoryview(b"")
        assert isinstance(entry, memoryview)
        for n, w, v in fields(entry):
            if n == 1 and w == _BYTES:
                key = bytes(v).decode("utf-8")  # type: ignore[arg-type]
            elif n == 2 and w == _BYTES:
                value = v  # type: ignore[assignment]
        if key is None:
            raise ValueError("a map entry has no key")
        out[key] = value
    return out


def features(buf: bytes | memoryview) -> dict[str, Feature]:
    """A ``Features`` message: name -> Feature."""
    return {k: _feature(v) for k, v in _map(memoryview(buf)).items()}


def feature_lists(buf: bytes | memoryview) -> dict[str, list[Feature]]:
    """A ``FeatureLists`` message: name -> one Feature per step."""
    out = {}
    for k, v in _map(memoryview(buf)).items():
        out[k] = [_feature(f) for n, w, f in fields(v) if n == 1 and w == _BYTES]  # type: ignore[arg-type]
    return out


def parse_record(buf: bytes | memoryview) -> tuple[dict[str, Feature], dict[str, list[Feature]] | None]:
    """A serialized Example -> (its features, None); a SequenceExample -> (its context, its feature lists).

    The two share field 1; a record with a field 2 is a SequenceExample."""
    top: dict[int, memoryview] = {}
    for number, wire, value in fields(buf):
        if number in (1, 2):
            if wire != _BYTES:
                raise ValueError(f"field {number} of the record has wire type {wire}, not a message")
            top[number] = value  # type: ignore[assignment]
    ctx = features(top[1]) if 1 in top else {}
    return ctx, (feature_lists(top[2]) if 2 in top else None)
