"""The wire format of the inference service, shared by the server and :class:`~dexvla_client.DexClient`.

Two request styles reach the same policy:

- ``POST /process_frame`` (Dexbotic's): a multipart form with ``text``, one or more ``image`` files (PNG or
  JPEG, in the policy's camera order), optional ``states`` (a JSON list of numbers) and
  ``episode_first_frame`` (``'True'``/``'False'``). The answer is ``{"response": [[...], ...]}``.
- ``POST /v1/act``: one typed observation as JSON or msgpack (``Content-Type: application/json`` or
  ``application/msgpack``)::

      {"prompt": str, "state": [float], "images": {camera: image}, "session": str (optional),
       "reset": bool (optional; true on an episode's first frame), "step": int (optional),
       "prefix": [[float]] (optional: real-time chunking's frozen prefix, K x action_dim), "delay": int}

  where an ``image`` is ``{"format": "png"|"jpeg", "data": bytes}`` or ``{"format": "raw", "shape":
  [H, W, 3], "data": bytes}`` (uint8, row-major); in JSON ``data`` is base64. The answer (in the request's
  format) is ``{"actions": [[...]], "meaning": "absolute"|"delta"|"relative", "gripper_dims": [...],
  "horizon": T, "timings": {...}}``.

Everything here raises :class:`RequestError` (an HTTP status and a one-line message) on bad input.

The client's side of the format is the light client's (``dexvla_client.wire``, packages/dexvla-client): the
content types ``JSON``, ``MSGPACK``, ``MSGPACK_TYPES`` and ``raw_image`` are defined there and re-exported here; the
form body a client sends and the check of the chunks it gets back are there alone.
"""

from __future__ import annotations

import base64
import io
import json
import math
from dataclasses import dataclass, replace
from typing import Any

import msgpack
import multipart
import numpy as np
from dexvla_client.wire import JSON, MSGPACK, MSGPACK_TYPES, raw_image  # noqa: F401 - raw_image: the format's, re-exported
from PIL import Image, UnidentifiedImageError

IMAGE_FORMATS = ("png", "jpeg")


class RequestError(Exception):
    """A request the server refuses: ``status`` (4xx) and a message naming the field at fault."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


FULL_HD_PIXELS = 1920 * 1080
FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_STEP = 2**63 - 1  # steps are int64 in the model's inputs


@dataclass
class Limits:
    """What one request may hold.

    Args:
        max_request_bytes: the largest request body (413 past it, before it is read when declared).
        max_images: images in one request.
        max_image_pixels: width x height of one image, checked from its header before a pixel is decoded;
            None derives it from the policy (:meth:`for_images`): the larger of Full HD and 16x the largest image
            the policy consumes or was recorded at.
        max_state_dims: numbers in the state.
        max_prompt_chars: characters in the instruction.
        max_field_bytes: a multipart field other than an image.
        max_form_parts: parts in a multipart form.
    """

    max_request_bytes: int = 32 * 1024 * 1024
    max_images: int = 8
    max_image_pixels: int | None = None
    max_state_dims: int = 1024
    max_prompt_chars: int = 4096
    max_field_bytes: int = 64 * 1024
    max_form_parts: int = 32

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"Limits.{name} must be a positive integer, got {value!r}")

    def for_images(self, sizes: list[list[int]]) -> Limits:
        """These limits with ``max_image_pixels`` set: as given, or derived from the policy's image sizes
        ([height, width] each)."""
        if self.max_image_pixels is not None:
            return self
        largest = max((int(h) * int(w) for h, w in sizes), default=0)
        return replace(self, max_image_pixels=max(FULL_HD_PIXELS, 16 * largest))

    @property
    def pixels(self) -> int:
        return self.max_image_pixels if self.max_image_pixels is not None else FULL_HD_PIXELS


# ---------------------------------------------------------------------------------------------- images
def decode_image(raw: bytes, where: str, limits: Limits) -> np.ndarray:
    """PNG/JPEG bytes -> uint8 HxWx3; the size is checked from the header before any pixel is decoded."""
    if not raw:
        raise RequestError(400, f"{where}: empty image")
    limit = limits.pixels
    try:
        with Image.open(io.BytesIO(raw), formats=("PNG", "JPEG")) as img:  # reads the header only
            w, h = img.size
            if w * h > limit:
                raise RequestError(413, f"{where}: image of {w}x{h} pixels exceeds the limit of {limit}")
            img.load()
            arr = np.asarray(img.convert("RGB") if img.mode != "RGB" else img, dtype=np.uint8)
    except RequestError:
        raise
    except Image.DecompressionBombError:  # a header past PIL's own limit (only when ours is set above it)
        raise RequestError(413, f"{where}: image exceeds the limit of {limit} pixels") from None
    except UnidentifiedImageError:
        raise RequestError(415, f"{where}: not a PNG or JPEG image") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise RequestError(400, f"{where}: not a readable PNG/JPEG image ({e})") from None
    return np.ascontiguousarray(arr)


def encode_image(image: np.ndarray, fmt: str = "png", quality: int = 95) -> bytes:
    """uint8 HxWx3 -> PNG (lossless, default) or JPEG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format=fmt.upper(),
                                                           **({"quality": quality} if fmt == "jpeg" else {}))
    return buf.getvalue()


def _typed_image(entry: Any, where: str, limits: Limits, b64: bool) -> np.ndarray:
    if not isinstance(entry, dict):
        raise RequestError(400, f"{where}: an image is an object with 'format' and 'data'")
    fmt, data = entry.get("format"), entry.get("data")
    if b64:
        if not isinstance(data, str):
            raise RequestError(400, f"{where}.data: a base64 string expected")
        try:
            data = base64.b64decode(data, validate=True)
        except ValueError:
            raise RequestError(400, f"{where}.data: not valid base64") from None
    if not isinstance(data, (bytes, bytearray)):
        raise RequestError(400, f"{where}.data: bytes expected")
    if fmt in IMAGE_FORMATS:
        return decode_image(bytes(data), where, limits)
    if fmt != "raw":
        raise RequestError(400, f"{where}.format: one of {', '.join(IMAGE_FORMATS)}, raw; got {fmt!r}")
    shape = entry.get("shape")
    if (not isinstance(shape, list) or len(shape) != 3 or shape[2] != 3
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape)):
        raise RequestError(400, f"{where}.shape: [H, W, 3] of positive integers expected, got {shape!r}")
    if shape[0] * shape[1] > limits.pixels:
        raise RequestError(413, f"{where}: image of {shape[1]}x{shape[0]} pixels exceeds the limit of "
                                f"{limits.pixels}")
    if len(data) != shape[0] * shape[1] * 3:
        raise RequestError(400, f"{where}.data: {len(data)} bytes, shape {shape} needs {shape[0] * shape[1] * 3}")
    return np.frombuffer(bytes(data), dtype=np.uint8).reshape(shape)


# ---------------------------------------------------------------------------------------------- fields
def parse_state(value: Any, where: str, limits: Limits) -> np.ndarray:
    """A flat list of finite float32 numbers (or its JSON text) -> float32 array."""
    if isinstance(value, (str, bytes)):
        try:
            value = json.loads(value)
        except (ValueError, RecursionError):
            raise RequestError(400, f"{where}: not valid JSON (or nested too deep)") from None
    if not isinstance(value, list) or not value:
        raise RequestError(400, f"{where}: a non-empty list of numbers expected")
    if len(value) > limits.max_state_dims:
        raise RequestError(413, f"{where}: {len(value)} values exceed the limit of {limits.max_state_dims}")
    numbers = []
    for i, v in enumerate(value):
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise RequestError(400, f"{where}[{i}]: a number expected, got {type(v).__name__}")
        try:
            f = float(v)
        except OverflowError:
            f = float("inf")
        if not math.isfinite(f) or abs(f) > FLOAT32_MAX:
            raise RequestError(400, f"{where}[{i}]: NaN, infinite or beyond float32's range")
        numbers.append(f)
    return np.asarray(numbers, dtype=np.float32)


def parse_flag(value: Any, where: str) -> bool:
    if isinstance(value, bool):
        return value
    if value in ("True", "true", "1"):
        return True
    if value in ("False", "false", "0", None, ""):
        return False
    raise RequestError(400, f"{where}: 'True' or 'False' expected, got {value!r}")


def parse_prompt(value: Any, where: str, limits: Limits) -> str:
    if not isinstance(value, str):
        raise RequestError(400, f"{where}: a string expected")
    if len(value) > limits.max_prompt_chars:
        raise RequestError(413, f"{where}: {len(value)} characters exceed the limit of {limits.max_prompt_chars}")
    return value


@dataclass
class ActRequest:
    """A parsed observation (either request style), ready for the inference queue."""

    prompt: str
    images: list[np.ndarray] | dict[str, np.ndarray]  # in camera order (process_frame) or by camera name
    state: np.ndarray | None
    reset: bool = False
    session: str = ""
    step: int | None = None
    prefix: np.ndarray | None = None  # real-time chunking: float32 [K, D] in the served meaning
    delay: int = 0


FORM_FIELDS = ("text", "states", "episode_first_frame")  # besides the 'image' files; other fields are ignored
MAX_PART_HEADER_BYTES = 8192  # one header line of a form part
MAX_PART_HEADERS = 8


@dataclass
class FormPart:
    name: str
    filename: str | None  # None: a plain field
    content_type: str  # "" when the part has none
    data: bytes

    def text(self, where: str) -> str:
        try:
            return self.data.decode("utf-8")
        except UnicodeDecodeError:
            raise RequestError(400, f"{where}: not UTF-8 text") from None


def parse_form(body: bytes, content_type: str, limits: Limits) -> list[FormPart]:
    """The parts of a ``multipart/form-data`` body, in order, by the ``multipart`` library's push parser in
    strict mode: a body without its boundary or cut short, junk after a delimiter, a part without one
    ``Content-Disposition: form-data; name=...``, more than ``limits.max_form_parts`` parts, more than
    ``MAX_PART_HEADERS`` headers or a header line over ``MAX_PART_HEADER_BYTES`` in a part are refused with a
    4xx naming the part where it can. A preamble and an epilogue are ignored (RFC 2046)."""
    kind, options = multipart.parse_options_header(content_type)
    if kind != "multipart/form-data":
        raise RequestError(415, f"multipart/form-data expected, not {kind or 'nothing'}")
    boundary = options.get("boundary")
    if not boundary:
        raise RequestError(400, "Content-Type multipart/form-data lacks its boundary parameter")
    parts: list[FormPart] = []
    segment, chunks = None, []
    try:
        parser = multipart.PushMultipartParser(
            boundary, content_length=len(body), max_header_size=MAX_PART_HEADER_BYTES,
            max_header_count=MAX_PART_HEADERS, max_segment_size=limits.max_request_bytes,
            max_segment_count=limits.max_form_parts, strict=True)
        with parser:
            for event in parser.parse(body):
                if event is None:
                    parts.append(FormPart(segment.name, segment.filename, segment.content_type or "",
                                          chunks[0] if len(chunks) == 1 else b"".join(chunks)))
                    segment = None
                elif isinstance(event, multipart.MultipartSegment):
                    segment, chunks = event, []
                    if sum(name == "Content-Disposition" for name, _ in segment.headerlist) > 1:
                        raise RequestError(400, f"multipart body, part {len(parts)}: two Content-Disposition "
                                                "headers")
                else:
                    chunks.append(event)
    except multipart.MultipartError as e:
        message = e.args[0] if e.args else type(e).__name__
        where = "multipart body" + (f", part {len(parts)}" if parts or segment is not None else "") + \
            (f" ({segment.name!r})" if segment is not None else "")
        if isinstance(e, multipart.ParserLimitReached):
            if "segment count" in message:
                raise RequestError(413, f"more than {limits.max_form_parts} parts in the form") from None
            raise RequestError(413, f"{where}: {message}") from None
        hint = " (truncated body?)" if "end of multipart stream" in message else ""
        raise RequestError(400, f"{where}: {message}{hint}") from None
    return parts


def parse_process_frame(body: bytes, content_type: str, limits: Limits) -> ActRequest:
    """A Dexbotic ``/process_frame`` body (``multipart/form-data``, as ``requests.post(data=..., files=...)``
    sends it): at most one of each field, one or more ``image`` parts in camera order."""
    fields, images = _form_fields(parse_form(body, content_type, limits), limits)
    if "text" not in fields:
        raise RequestError(400, "form field 'text' (the instruction) is missing")
    prompt = parse_prompt(fields["text"].text("field 'text'"), "field 'text'", limits)
    states = fields["states"].text("field 'states'") if "states" in fields else ""
    first = fields["episode_first_frame"].text("field 'episode_first_frame'") if "episode_first_frame" in fields \
        else None
    arrays = [decode_image(p.data, f"image {i} ({p.filename or 'unnamed'})", limits) for i, p in enumerate(images)]
    state = parse_state(states, "field 'states'", limits) if states else None
    return ActRequest(prompt=prompt, images=arrays, state=state,
                      reset=parse_flag(first, "field 'episode_first_frame'"))


def _form_fields(parts: list[FormPart], limits: Limits) -> tuple[dict[str, FormPart], list[FormPart]]:
    """The form's named fields (each at most once) and its 'image' parts, with their sizes checked."""
    fields: dict[str, FormPart] = {}
    images: list[FormPart] = []
    for part in parts:
        if part.name == "image":
            images.append(part)
            continue
        if len(part.data) > limits.max_field_bytes:
            raise RequestError(413, f"field {part.name[:40]!r} of {len(part.data)} bytes exceeds the limit of "
                                    f"{limits.max_field_bytes}")
        if part.name in FORM_FIELDS:
            if part.name in fields:
                raise RequestError(400, f"field {part.name!r} is given twice")
            fields[part.name] = part
    if not images:
        raise RequestError(400, "no 'image' file in the form")
    if len(images) > limits.max_images:
        raise RequestError(413, f"{len(images)} images exceed the limit of {limits.max_images}")
    return fields, images


def decode_body(body: bytes, content_type: str) -> dict[str, Any]:
    """A JSON or msgpack body -> its top-level object."""
    kind = content_type.split(";")[0].strip().lower()
    try:
        if kind in MSGPACK_TYPES:
            obj = msgpack.unpackb(body, raw=False, strict_map_key=True)
        elif kind == JSON or kind == "":
            obj = json.loads(body)
        else:
            raise RequestError(415, f"Content-Type {content_type!r}: use {JSON} or {MSGPACK}")
    except RequestError:
        raise
    except (ValueError, RecursionError) as e:  # msgpack's errors (ExtraData, FormatError, ...) are ValueErrors
        raise RequestError(400, f"body is not valid {'msgpack' if kind in MSGPACK_TYPES else 'JSON'} ({e})") from None
    if not isinstance(obj, dict):
        raise RequestError(400, "body must be an object")
    return obj


def parse_act(obj: dict[str, Any], limits: Limits, b64: bool) -> ActRequest:
    """A ``/v1/act`` observation object (``b64``: images' data is base64, as in JSON)."""
    known = {"prompt", "state", "images", "session", "reset", "step", "prefix", "delay"}
    unknown = sorted(set(obj) - known)
    if unknown:
        raise RequestError(400, f"unknown field(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")
    for name in ("prompt", "images"):
        if name not in obj:
            raise RequestError(400, f"field {name!r} is missing")
    prompt = parse_prompt(obj["prompt"], "field 'prompt'", limits)
    images = obj["images"]
    if not isinstance(images, dict) or not images:
        raise RequestError(400, "field 'images': an object camera -> image expected")
    if len(images) > limits.max_images:
        raise RequestError(413, f"{len(images)} images exceed the limit of {limits.max_images}")
    arrays = {str(k): _typed_image(v, f"images.{k}", limits, b64) for k, v in images.items()}
    session = obj.get("session", "")
    if not isinstance(session, str) or len(session) > 256:
        raise RequestError(400, "field 'session': a string of at most 256 characters expected")
    step = obj.get("step")
    if step is not None and (not isinstance(step, int) or isinstance(step, bool) or not 0 <= step <= MAX_STEP):
        raise RequestError(400, f"field 'step': an integer in 0..2**63-1 expected, got {str(step)[:40]}")
    state = parse_state(obj["state"], "field 'state'", limits) if obj.get("state") is not None else None
    prefix, delay = parse_prefix(obj.get("prefix"), obj.get("delay", 0), limits)
    return ActRequest(prompt=prompt, images=arrays, state=state,
                      reset=parse_flag(obj.get("reset", False), "field 'reset'"), session=session, step=step,
                      prefix=prefix, delay=delay)


def parse_prefix(value: Any, delay: Any, limits: Limits) -> tuple[np.ndarray | None, int]:
    """Real-time chunking's ``prefix`` (a list of equal-length lists of finite numbers) and ``delay``
    (0..len(prefix)); the policy checks the prefix against its horizon and action dims."""
    if value is None:
        if delay not in (0, None):
            raise RequestError(400, "field 'delay' goes with a 'prefix'")
        return None, 0
    if not isinstance(value, list) or not value or len(value) > limits.max_state_dims:
        raise RequestError(400, "field 'prefix': a non-empty list of action rows expected")
    rows = [parse_state(r, f"field 'prefix'[{i}]", limits) for i, r in enumerate(value)]
    if len({len(r) for r in rows}) != 1:
        raise RequestError(400, "field 'prefix': its rows have different lengths")
    if not isinstance(delay, int) or isinstance(delay, bool) or not 0 <= delay <= len(rows):
        raise RequestError(400, f"field 'delay': an integer in 0..{len(rows)} (the prefix's rows) expected, got "
                                f"{str(delay)[:40]}")
    return np.stack(rows), delay


def encode_body(obj: dict[str, Any], kind: str) -> bytes:
    if kind in MSGPACK_TYPES:
        return msgpack.packb(obj, use_bin_type=True)
    return json.dumps(obj, allow_nan=False).encode()
