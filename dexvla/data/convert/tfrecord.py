"""TFRecord files without TensorFlow: the record framing, both of its CRC-32C checks, and CRC-32C itself.

A record is ``uint64 length`` (little-endian), ``uint32 masked_crc32c(length bytes)``, ``data[length]``,
``uint32 masked_crc32c(data)``; a masked CRC is ``((crc >> 15) | (crc << 17)) + 0xa282ead8`` (mod 2**32).
Files compressed with gzip (TFRecordOptions GZIP) are read through ``gzip``. Every problem is a
:class:`DexdataError` naming the file and the record (counted from 0).

CRC-32C (Castagnoli, reflected polynomial 0x82f63b78) is computed with numpy: the data is cut into equal
blocks whose CRC registers advance side by side (one table lookup per byte, vectorised across blocks), then
the blocks are chained with the linear map that advances a register over a block of zeros (kept as four
byte tables per block length), since a register after ``a + b`` is that map of the register after ``a``,
xor the register of ``b`` alone.
"""

from __future__ import annotations

import gzip
import math
import struct
from functools import lru_cache
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from ..errors import DexdataError

POLY = 0x82F63B78
MASK_DELTA = 0xA282EAD8
_PARALLEL_MIN = 4096  # below this many bytes the plain loop is faster


def _table() -> np.ndarray:
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(POLY), t >> 1).astype(np.uint32)
    return t


_TABLE = _table()
_TABLE_LIST: list[int] = _TABLE.tolist()


def _advance(reg: int, data: bytes | memoryview) -> int:
    """The raw CRC register after ``data`` (no initial value or final xor)."""
    t = _TABLE_LIST
    for b in data:
        reg = t[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


@lru_cache(maxsize=16)
def _zeros(n: int) -> tuple[list[int], list[int], list[int], list[int]]:
    """The register after ``n`` zero bytes, as a linear map of the register before: one 256-entry table per
    byte of the register (xor the four lookups)."""
    x = (np.arange(256, dtype=np.uint32)[None, :] << (8 * np.arange(4, dtype=np.uint32))[:, None]).reshape(-1)
    for _ in range(n):
        x = _TABLE[x & 0xFF] ^ (x >> 8)
    z = x.reshape(4, 256).tolist()
    return z[0], z[1], z[2], z[3]


def crc32c(data: bytes | memoryview) -> int:
    """CRC-32C of ``data``."""
    n = len(data)
    if n < _PARALLEL_MIN:
        return _advance(0xFFFFFFFF, data) ^ 0xFFFFFFFF
    length = max(64, math.isqrt(n // 6))  # block length: numpy steps (per byte of a block) ~ chaining steps
    blocks = n // length
    lanes = np.frombuffer(data, dtype=np.uint8, count=blocks * length).reshape(blocks, length).T.copy()
    regs = np.zeros(blocks, dtype=np.uint32)
    for row in lanes:
        regs = _TABLE[(regs ^ row) & 0xFF] ^ (regs >> 8)
    z0, z1, z2, z3 = _zeros(length)
    reg = 0xFFFFFFFF
    for r in regs.tolist():
        reg = z0[reg & 0xFF] ^ z1[(reg >> 8) & 0xFF] ^ z2[(reg >> 16) & 0xFF] ^ z3[reg >> 24] ^ r
    return _advance(reg, memoryview(data)[blocks * length:]) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | memoryview) -> int:
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + MASK_DELTA) & 0xFFFFFFFF


def _open(path: Path) -> BinaryIO:
    f = open(path, "rb")
    if f.read(2) == b"\x1f\x8b":
        f.close()
        return gzip.open(path, "rb")  # type: ignore[return-value]
    f.seek(0)
    return f


def _read(f: BinaryIO, n: int, path: Path, index: int, what: str) -> bytes:
    try:
        data = f.read(n)
    except (OSError, EOFError) as e:  # a damaged gzip stream
        raise DexdataError(path, f"record {index}: cannot read its {what}: {e}") from None
    if len(data) < n:
        raise DexdataError(path, f"record {index}: truncated: its {what} needs {n} bytes, the file ends after "
                                 f"{len(data)}")
    return data


def read_records(path: str | Path) -> Iterator[bytes]:
    """The records of one TFRecord file, in order, each checked against both of its CRCs."""
    path = Path(path)
    try:
        f = _open(path)
    except OSError as e:
        raise DexdataError(path, f"cannot read: {e.strerror or e}") from None
    with f:
        index = 0
        while True:
            try:
                first = f.read(1)
            except (OSError, EOFError) as e:
                raise DexdataError(path, f"record {index}: cannot read it: {e}") from None
            if not first:
                return
            head = first + _read(f, 11, path, index, "header")
            (length,), (stored,) = struct.unpack("<Q", head[:8]), struct.unpack("<I", head[8:])
            got = masked_crc32c(head[:8])
            if got != stored:
                raise DexdataError(path, f"record {index}: the CRC-32C of its length does not match (stored "
                                         f"0x{stored:08x}, computed 0x{got:08x}): the file is damaged")
            data = _read(f, length, path, index, "data")
            (stored,) = struct.unpack("<I", _read(f, 4, path, index, "data CRC"))
            got = masked_crc32c(data)
            if got != stored:
                raise DexdataError(path, f"record {index}: the CRC-32C of its {length} bytes of data does not match "
                                         f"(stored 0x{stored:08x}, computed 0x{got:08x}): the file is damaged")
            yield data
            index += 1
