"""What a client puts on the wire and checks of what comes back, on numpy, msgpack and the standard library: the
content types, the ``raw`` image form of ``/v1/act``, PNG files and the multipart form of ``/process_frame``, and the
check every returned chunk passes. The server's side of the same format (parsing, limits, image decoding) is
``dexvla.serve.protocol``, which takes these names from here.

Routes (``dexvla serve``):

- ``POST /v1/act``: ``{"prompt", "state", "images": {camera: image}, "session", "reset", "step"}`` as msgpack or
  JSON, an image ``{"format": "raw", "shape": [H, W, 3], "data": bytes}`` or ``{"format": "png"|"jpeg", "data"}``
  (base64 in JSON) -> ``{"actions", "meaning", "gripper_dims", "horizon", "timings"}``;
- ``POST /process_frame`` (Dexbotic's): a multipart form with ``text``, ``image`` files in the policy's camera
  order, optional ``states`` (a JSON list) and ``episode_first_frame`` -> ``{"response": [[...]]}``;
- ``GET /v1/info`` (:class:`~dexvla_client.types.PolicyInfo`), ``GET /healthz``.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np

JSON = "application/json"
MSGPACK = "application/msgpack"
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack")


def raw_image(image: np.ndarray) -> dict[str, Any]:
    """The msgpack form of an image that needs no decoding: ``{"format": "raw", "shape", "data"}``."""
    a = np.ascontiguousarray(image, dtype=np.uint8)
    return {"format": "raw", "shape": list(a.shape), "data": a.tobytes()}


_PNG_COLOUR = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type (grey, RGB, RGBA)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png(image: np.ndarray, level: int = 6) -> bytes:
    """uint8 HxW, HxWx1, HxWx3 or HxWx4 -> PNG bytes (lossless; every row with PNG's ``Up`` filter, deflated at
    zlib ``level``)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"a PNG image is uint8, got {a.dtype}")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in _PNG_COLOUR or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"a PNG image is HxW, HxWx1, HxWx3 or HxWx4, got shape {list(np.shape(image))}")
    h, w, c = a.shape
    rows = a.reshape(h, w * c)
    up = rows.copy()
    up[1:] -= rows[:-1]  # uint8 arithmetic wraps modulo 256, as the filter is defined
    filtered = np.empty((h, w * c + 1), np.uint8)
    filtered[:, 0] = 2  # filter type Up (the first row's prior row is zeros: its own bytes)
    filtered[:, 1:] = up
    header = struct.pack(">IIBBBBB", w, h, 8, _PNG_COLOUR[c], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header)
            + _png_chunk(b"IDAT", zlib.compress(filtered.tobytes(), level)) + _png_chunk(b"IEND", b""))


def multipart(parts: list[tuple[str, str | None, bytes]], boundary: str) -> bytes:
    """A multipart/form-data body of (name, filename or None, bytes) parts."""
    out = []
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        head = f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
        if filename:
            head += "Content-Type: image/png\r\n"
        out += [head.encode(), b"\r\n", data, b"\r\n"]
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out)


def check_actions(actions: Any, horizon: int | None = None, action_dim: int | None = None) -> np.ndarray:
    """A chunk from any server -> float32 [T, D]; raises ``ValueError`` naming what is wrong (wrong shape,
    non-numbers, NaN/inf) so callers can fail an episode with the reason."""
    try:
        arr = np.asarray(actions, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError("actions are not a rectangular list of numbers") from None
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"actions must be [T, D], got shape {list(arr.shape)}")
    if action_dim is not None and arr.shape[1] != action_dim:
        raise ValueError(f"actions have {arr.shape[1]} dims, the server's info says {action_dim}")
    if horizon is not None and arr.shape[0] > horizon:
        raise ValueError(f"chunk of {arr.shape[0]} actions exceeds the announced horizon {horizon}")
    if not np.isfinite(arr).all():
        raise ValueError("actions hold NaN or infinite values")
    return arr
