"""The openpi websocket protocol, both ways.

**Serving** (``dexvla serve CKPT --protocol openpi``): :class:`OpenpiServer` speaks openpi's policy-server protocol
on its own port, in the process that serves the HTTP routes, in front of the same :class:`~dexvla.serve.server.
PolicyApp` (so the same inference queue: dynamic batching, sessions, the :class:`~dexvla.serve.server.Servable`):

- on connect the server sends one binary frame, msgpack of the metadata: the policy's ``PolicyInfo`` fields,
  ``openpi_map`` (openpi key -> camera | "state" | "prompt") and ``server: "dexvla"``;
- then each binary frame from the client is a msgpack-numpy observation dict (the keys of ``openpi_map``), and
  each answer is ``{"actions": float32 [T, D], "server_timing": {"infer_ms", "prev_total_ms"}, "policy_timing":
  {"queue_ms", "model_ms", "batch"}}``;
- an observation the server cannot use (not msgpack, a text frame, a missing key, a wrong shape or dtype, a policy
  that fails) is answered by a text frame with a one-line message, then the connection is closed with code 1011;
  the server serves on. A frame over ``max_message_bytes`` is closed by the websockets library with 1009;
- ``GET /healthz`` on the same port answers 200 ``OK``; with a token, the websocket handshake needs
  ``Authorization: Api-Key TOKEN`` (what openpi's client sends) or ``Bearer TOKEN`` (401 otherwise).

Each connection is one session: its first observation resets a stateful policy (MemoryVLA).

msgpack-numpy decoding (:func:`unpackb`) only ever builds numeric arrays from bytes: the dtype must be a bool,
integer or float type (object, void/structured, string, complex and datetime dtypes are refused) and the byte count
must match the shape; nothing is unpickled, imported or called.

**Calling an openpi server** (``dexvla serve --openpi-upstream JSON``): :class:`OpenpiUpstream` is a Servable
that forwards each observation to an openpi policy server and returns its actions as chunks, so any openpi server
can be driven through dexvla's HTTP routes and clients; ``dostwins eval openpi://HOST:PORT`` runs it.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from dexvla_client import openpi_keys
from dexvla_client.openpi_keys import TARGETS

from ..policies.types import ACTION_MEANINGS, ActionChunk, Observation, PolicyInfo
from .protocol import JSON, Limits, RequestError, encode_body
from .transport import Reply, error_reply

if TYPE_CHECKING:
    from .server import PolicyApp

log = logging.getLogger("dexvla.serve.openpi")
DEFAULT_PORT = 8000  # openpi's
NUMERIC_KINDS = "biuf"  # numpy dtype kinds a frame may hold: bool, signed and unsigned integers, floats
MAX_DIMS = 8
CLOSE_ERROR = 1011  # websocket close code after an error message (openpi's server does the same)


class OpenpiError(Exception):
    """An observation (or answer) that breaks the protocol: the one-line message the peer is told."""


# ---------------------------------------------------------------------------------------------- msgpack-numpy
def _encode(obj: Any) -> Any:  # noqa: ANN401 - msgpack's default hook
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in NUMERIC_KINDS:
        raise TypeError(f"cannot send a {obj.dtype} array: numbers only")
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__}")


def packb(obj: Any) -> bytes:  # noqa: ANN401 - any msgpack-able value with numpy arrays in it
    """msgpack with numpy arrays and scalars in openpi's msgpack-numpy form."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _dtype(value: Any) -> np.dtype:  # noqa: ANN401 - the wire's dtype field
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str) or len(value) > 8:
        raise OpenpiError(f"array dtype {str(value)[:40]!r}: a numpy dtype string such as '<f4' expected")
    try:
        dt = np.dtype(value)
    except TypeError:
        raise OpenpiError(f"array dtype {value!r}: not a numpy dtype") from None
    if dt.kind not in NUMERIC_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise OpenpiError(f"array dtype {value!r} ({dt}): only bool, integer and float arrays are accepted")
    return dt


def _get(d: dict, name: str) -> Any:  # noqa: ANN401 - openpi packs its keys as bytes; accept str too
    return d[name.encode()] if name.encode() in d else d.get(name)


def _decode(d: dict) -> Any:  # noqa: ANN401 - msgpack's object hook
    if _get(d, "__ndarray__") is not None:
        dt = _dtype(_get(d, "dtype"))
        shape, data = _get(d, "shape"), _get(d, "data")
        if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_DIMS
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
            raise OpenpiError(f"array shape {str(shape)[:60]}: a list of at most {MAX_DIMS} sizes expected")
        if not isinstance(data, bytes):
            raise OpenpiError("array data: bytes expected")
        if math.prod(shape) * dt.itemsize != len(data):
            raise OpenpiError(f"array of shape {list(shape)} and dtype {dt.str} needs "
                              f"{math.prod(shape) * dt.itemsize} bytes, the frame holds {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if _get(d, "__npgeneric__") is not None:
        dt, value = _dtype(_get(d, "dtype")), _get(d, "data")
        if not isinstance(value, (bool, int, float)):
            raise OpenpiError(f"numpy scalar of dtype {dt.str}: a number expected, got {type(value).__name__}")
        try:
            return dt.type(value)
        except (OverflowError, ValueError):
            raise OpenpiError(f"numpy scalar {value!r} does not fit dtype {dt.str}") from None
    return d


def unpackb(data: bytes) -> Any:  # noqa: ANN401 - whatever the frame holds
    """A msgpack-numpy frame -> its value; arrays come back read-only. Anything else (not msgpack, a refused dtype,
    sizes that do not add up) is an :class:`OpenpiError`."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except OpenpiError:
        raise
    except (ValueError, TypeError, RecursionError) as e:  # msgpack's errors (ExtraData, FormatError, ...)
        raise OpenpiError(f"the frame is not msgpack ({type(e).__name__}: {str(e)[:80]})") from None


# ---------------------------------------------------------------------------------------------- observations
def _image(value: Any, where: str, limits: Limits) -> np.ndarray:  # noqa: ANN401
    if not isinstance(value, np.ndarray):
        raise OpenpiError(f"{where}: an image array (uint8 [H, W, 3]) expected, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise OpenpiError(f"{where}: uint8 pixels expected, got {value.dtype}")
    if value.ndim == 3 and value.shape[0] == 3 and value.shape[2] != 3:  # channels first
        value = value.transpose(1, 2, 0)
    if value.ndim != 3 or value.shape[2] != 3 or not value.shape[0] or not value.shape[1]:
        raise OpenpiError(f"{where}: shape {list(value.shape)}, [H, W, 3] (or [3, H, W]) expected")
    if value.shape[0] * value.shape[1] > limits.pixels:
        raise OpenpiError(f"{where}: image of {value.shape[1]}x{value.shape[0]} pixels exceeds the limit of "
                          f"{limits.pixels}")
    return np.ascontiguousarray(value)


def _numbers(value: Any, where: str) -> np.ndarray:  # noqa: ANN401
    if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                for v in value):
        value = np.asarray(value, dtype=np.float64)
    elif isinstance(value, (int, float, np.generic)) and not isinstance(value, bool):
        value = np.asarray([value])
    if not isinstance(value, np.ndarray):
        raise OpenpiError(f"{where}: an array of numbers expected, got {type(value).__name__}")
    if value.ndim > 1:
        raise OpenpiError(f"{where}: shape {list(value.shape)}, a flat vector expected")
    out = value.astype(np.float32).reshape(-1)
    if not np.isfinite(out).all():
        raise OpenpiError(f"{where}: NaN, infinite or beyond float32's range")
    return out


def observation_from_openpi(obj: Any, keys: dict[str, str], info: PolicyInfo,  # noqa: ANN401
                            limits: Limits) -> Observation:
    """An openpi observation dict -> the policy's :class:`Observation`, by ``keys`` (openpi key -> camera | "state"
    | "prompt"); keys it does not name are ignored. Raises :class:`OpenpiError` naming the key at fault."""
    if not isinstance(obj, dict):
        raise OpenpiError(f"an observation is a map of openpi keys, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise OpenpiError(f"the observation lacks key(s) {', '.join(map(repr, missing))}; this server takes "
                          + ", ".join(f"{k!r} ({t})" for k, t in keys.items()))
    images, states, prompt = {}, [], ""
    for key, target in keys.items():
        value = obj[key]
        if target == "state":
            states.append(_numbers(value, f"{key!r} (state)"))
        elif target == "prompt":
            if isinstance(value, bytes):
                value = value.decode("utf-8", "replace")
            if not isinstance(value, str):
                raise OpenpiError(f"{key!r} (prompt): a string expected, got {type(value).__name__}")
            if len(value) > limits.max_prompt_chars:
                raise OpenpiError(f"{key!r} (prompt): {len(value)} characters exceed the limit of "
                                  f"{limits.max_prompt_chars}")
            prompt = value
        else:
            images[target] = _image(value, f"{key!r} (camera {target!r})", limits)
    state = np.concatenate(states) if states else np.zeros(0, np.float32)
    if state.shape[0] != info.state_dim:
        raise OpenpiError(f"the state ({', '.join(k for k, t in keys.items() if t == 'state') or 'no key'}) has "
                          f"{state.shape[0]} values, the policy takes {info.state_dim}")
    return Observation(images=images, state=state, prompt=prompt)


def resolve_keys(info: PolicyInfo, declared: dict[str, str] | None = None,
                 override: dict[str, str] | None = None) -> dict[str, str]:
    """The openpi keys a policy is served under: the defaults for its cameras and state, then a checkpoint's
    ``inference.openpi_map`` (``declared``), then the command line's ``--openpi-map`` (``override``); each step's
    entries replace those with the same key or target. ValueError on a mapping that does not fit the policy."""
    cameras = list(info.cameras)
    base = openpi_keys.resolve_keys(dict(declared or {}), cameras, info.state_dim)
    return openpi_keys.resolve_keys(dict(override or {}), cameras, info.state_dim, base=base)


def parse_key_map(items: list[str], flag: str = "--openpi-map") -> dict[str, str]:
    """``KEY=TARGET`` arguments -> {KEY: TARGET} (ValueError naming the bad one)."""
    out = {}
    for item in items or []:
        key, sep, target = item.partition("=")
        if not sep or not key.strip() or not target.strip():
            raise ValueError(f"{flag} {item!r}: KEY=TARGET expected (an openpi key, then a camera, state or prompt)")
        out[key.strip()] = target.strip()
    return out


# ---------------------------------------------------------------------------------------------- the server
class OpenpiServer:
    """openpi's websocket protocol in front of a :class:`~dexvla.serve.server.PolicyApp`'s inference queue, on a
    thread of its own with its own asyncio loop; bound by :meth:`start` (``OSError`` when the port is taken)."""

    def __init__(self, app: PolicyApp, keys: dict[str, str], host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 token: str = "", threads: int = 16, max_message_bytes: int | None = None):
        self.app = app
        self.info = app.info
        self.keys = dict(keys)
        self.host, self.requested_port = host, port
        self.token = token
        self.limits = app.limits
        self.max_message_bytes = max_message_bytes or self.limits.max_request_bytes
        self.pool = ThreadPoolExecutor(max(threads, app.config.max_batch), thread_name_prefix="dexvla-openpi")
        self.metadata = {**asdict(self.info), "openpi_map": self.keys, "server": "dexvla"}
        self._metadata_frame = packb(self.metadata)
        self._tokens = [f"Api-Key {token}".encode(), f"Bearer {token}".encode()]
        self.port = 0
        self.thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        host = self.host if self.host not in ("0.0.0.0", "") else "127.0.0.1"
        return f"ws://{host}:{self.port}"

    @property
    def serving_line(self) -> str:
        """``serving POLICY (MODEL) over openpi on ws://HOST:PORT``: what ``dexvla serve`` prints after the HTTP
        routes' line."""
        return f"serving {self.info.policy} ({self.info.model}) over openpi on {self.url}"

    def describe(self) -> dict[str, Any]:
        """What ``/v1/info`` adds under ``openpi``: the websocket URL and the observation keys."""
        return {"url": self.url, "observation": dict(self.keys)}

    def show_in_info(self) -> None:
        """Make the app's ``GET /v1/info`` answer include :meth:`describe` under ``openpi``."""
        reply = Reply(200, encode_body({**asdict(self.info), "openpi": self.describe()}, JSON), JSON)
        self.app.routes["/v1/info"] = ("GET", lambda request: reply)

    def start(self) -> OpenpiServer:
        """Bind and serve on a background thread; returns once it accepts connections."""
        self.thread = threading.Thread(target=self._serve, name="dexvla-openpi-server", daemon=True)
        self.thread.start()
        self._ready.wait()
        if self._error is not None:
            self.thread.join()
            self.pool.shutdown(wait=False)
            raise self._error
        return self

    def stop(self) -> None:
        """Stop accepting, close every connection, wait for the thread."""
        if self._loop is not None and self._stop is not None and self.thread is not None and self.thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self.thread.join(timeout=15)
        self.pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> OpenpiServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- the loop
    def _serve(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # noqa: BLE001 - a bind failure is re-raised by start() in the caller's thread
            self._error = e
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, self.host, self.requested_port, process_request=self._process_request,
                         compression=None, max_size=self.max_message_bytes,
                         logger=logging.getLogger("dexvla.serve.openpi.websockets")) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def _process_request(self, connection: Any, request: Any) -> Any:  # noqa: ANN401 - websockets' types
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.token:
            given = request.headers.get_all("Authorization")
            if len(given) != 1 or not any(hmac.compare_digest(given[0].encode("latin-1"), t) for t in self._tokens):
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token (header "
                                                                   "'Authorization: Api-Key TOKEN')\n")
        return None

    async def _handler(self, connection: Any) -> None:  # noqa: ANN401 - a websockets ServerConnection
        from websockets.exceptions import ConnectionClosed

        session = f"openpi-{connection.id}"
        loop = asyncio.get_running_loop()
        prev_total_ms: float | None = None
        first = True
        try:
            await connection.send(self._metadata_frame)
            while True:
                message = await connection.recv()
                t0 = time.perf_counter()
                try:
                    if isinstance(message, str):
                        raise OpenpiError("a text frame: send observations as binary msgpack frames")
                    reply = await loop.run_in_executor(self.pool, self._answer, message, first, session,
                                                       prev_total_ms)
                except OpenpiError as e:
                    log.info("openpi client %s refused: %s", connection.remote_address, e)
                    await self._refuse(connection, str(e))
                    return
                except Exception as e:  # a bug of this module: that client is told, the server serves on
                    log.exception("openpi client %s: the answer failed", connection.remote_address)
                    await self._refuse(connection, f"server error: {type(e).__name__}: {e}")
                    return
                first = False
                await connection.send(reply)
                prev_total_ms = 1000 * (time.perf_counter() - t0)
        except ConnectionClosed:
            return

    @staticmethod
    async def _refuse(connection: Any, message: str) -> None:  # noqa: ANN401 - a websockets ServerConnection
        """openpi's convention for an error: the message as a text frame, then close with 1011."""
        await connection.send(message)
        await connection.close(CLOSE_ERROR, message.encode()[:120].decode("utf-8", "ignore"))

    def _answer(self, message: bytes, reset: bool, session: str, prev_total_ms: float | None) -> bytes:
        """One observation frame -> the answer frame (on a pool thread: decoding, then the inference queue)."""
        t0 = time.perf_counter()
        obs = observation_from_openpi(unpackb(message), self.keys, self.info, self.limits)
        try:
            chunk, timings = self.app.queue.submit(obs, reset, session)
        except RequestError as e:
            raise OpenpiError(e.message) from None
        except Exception as e:  # noqa: BLE001 - the policy failed: this client is told, the server serves on
            raise OpenpiError(f"policy failed: {type(e).__name__}: {e}") from None
        server_timing = {"infer_ms": 1000 * (time.perf_counter() - t0)}
        if prev_total_ms is not None:
            server_timing["prev_total_ms"] = prev_total_ms
        return packb({"actions": np.asarray(chunk.actions, dtype=np.float32), "server_timing": server_timing,
                      "policy_timing": timings})


# ---------------------------------------------------------------------------------------------- an openpi upstream
@dataclass
class UpstreamSpec:
    """An openpi policy server served through dexvla's HTTP routes (``dexvla serve --openpi-upstream JSON``, these
    fields as JSON); ``dostwins eval openpi://HOST:PORT`` writes it from the server's metadata and the twin.

    Args:
        url: the openpi server, ws://HOST:PORT.
        keys: openpi observation key -> one of ``cameras``, "state" (at most one key) or "prompt".
        cameras: the cameras the HTTP side takes (``/v1/info``'s ``cameras``), in order.
        camera_sizes: camera -> [height, width] its images are recorded at.
        state_dim: numbers in the state the HTTP side takes (0: none).
        action_dim: dims of each returned action that are kept (its first ones); an answer with fewer is malformed.
        meaning: what the actions are: absolute | delta | relative | command.
        gripper_dims: the action dims that are grippers (absolute).
        controller: the controller the actions are for ("": the client's default).
        robot: the robot they are for ("": not said).
        horizon: actions per chunk (0: learned at start from the server's answer to a blank observation: black
            images, a zero state, an empty prompt).
        policy: the policy's name in ``/v1/info``.
        model: the model's name in ``/v1/info``.
        api_key: sent as ``Authorization: Api-Key KEY`` ("": none).
        timeout_s: seconds to connect, and to wait for one answer.
    """

    url: str
    keys: dict[str, str]
    cameras: list[str]
    camera_sizes: dict[str, list[int]] = field(default_factory=dict)
    state_dim: int = 0
    action_dim: int = 7
    meaning: str = "absolute"
    gripper_dims: list[int] = field(default_factory=list)
    controller: str = ""
    robot: str = ""
    horizon: int = 0
    policy: str = "openpi"
    model: str = ""
    api_key: str = ""
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.url.startswith(("ws://", "wss://")):
            raise ValueError(f"UpstreamSpec.url {self.url!r}: ws://HOST:PORT expected")
        if self.meaning not in ACTION_MEANINGS:
            raise ValueError(f"UpstreamSpec.meaning must be one of {list(ACTION_MEANINGS)}, got {self.meaning!r}")
        if self.action_dim < 1:
            raise ValueError(f"UpstreamSpec.action_dim must be at least 1, got {self.action_dim}")
        if list(self.values("state")) and not self.state_dim:
            raise ValueError("UpstreamSpec: a key carries the state but state_dim is 0")
        if len(list(self.values("state"))) > 1:
            raise ValueError("UpstreamSpec: the state goes to one openpi key")
        for key, target in self.keys.items():
            if target not in self.cameras and target not in TARGETS:
                raise ValueError(f"UpstreamSpec.keys[{key!r}] = {target!r}: not one of the cameras "
                                 f"({', '.join(self.cameras)}), 'state' or 'prompt'")
        missing = [c for c in self.cameras if c not in self.keys.values()]
        if missing:
            raise ValueError(f"UpstreamSpec: camera(s) {', '.join(missing)} have no openpi key")
        bad = [d for d in self.gripper_dims if not 0 <= d < self.action_dim]
        if bad:
            raise ValueError(f"UpstreamSpec.gripper_dims {bad} outside the {self.action_dim} action dims")

    def values(self, target: str) -> list[str]:
        """The openpi keys that carry ``target``."""
        return [k for k, t in self.keys.items() if t == target]

    @classmethod
    def from_json(cls, text: str) -> UpstreamSpec:
        try:
            data = json.loads(text)
        except ValueError as e:
            raise ValueError(f"--openpi-upstream: not JSON ({e})") from None
        if not isinstance(data, dict):
            raise ValueError("--openpi-upstream: a JSON object of UpstreamSpec fields expected")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"--openpi-upstream: unknown field(s) {', '.join(unknown)} (known: "
                             f"{', '.join(sorted(known))})")
        try:
            return cls(**data)
        except TypeError as e:
            raise ValueError(f"--openpi-upstream: {e}") from None


class OpenpiUpstream:
    """A :class:`~dexvla.serve.server.Servable` whose chunks come from an openpi policy server: each observation
    goes out under the spec's keys, each answer's ``actions`` [T, >= action_dim] come back cut to ``action_dim``.
    Connects at construction (reading the metadata; ``ConnectionError`` when nothing answers) and again after the
    server closed the connection (it does after an error). Without a ``horizon`` it asks once, at construction, for
    the chunk of a blank observation to learn it (a refusal is a ``ValueError``)."""

    stateful = False

    def __init__(self, spec: UpstreamSpec):
        self.spec = spec
        self.conn: Any = None
        self.lock = threading.Lock()  # one frame out and its answer back at a time (the health route reconnects)
        self.metadata: dict[str, Any] = {}
        self._connect()
        self.horizon = spec.horizon or self._probe()

    def _probe(self) -> int:
        s = self.spec
        images = {c: np.zeros((*s.camera_sizes.get(c, [224, 224]), 3), np.uint8) for c in s.cameras}
        try:
            chunk = self.act(Observation(images=images, state=np.zeros(s.state_dim, np.float32), prompt=""))
        except (RuntimeError, ValueError, OpenpiError, TimeoutError) as e:
            self.close()
            raise ValueError(f"the openpi server at {s.url} announces no horizon, and its answer to a blank "
                             f"observation (to learn it) failed: {e}") from None
        return int(chunk.actions.shape[0])

    def _connect(self) -> None:
        from websockets.exceptions import WebSocketException
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.spec.api_key}"} if self.spec.api_key else None
        try:
            self.conn = connect(self.spec.url, compression=None, max_size=None, additional_headers=headers,
                                open_timeout=self.spec.timeout_s, proxy=None)
            first = self.conn.recv(timeout=self.spec.timeout_s)
        except (OSError, TimeoutError) as e:
            self.close()
            raise ConnectionError(f"no openpi policy server at {self.spec.url}: {type(e).__name__}: {e}") from None
        except (WebSocketException, ValueError) as e:  # websockets' handshake errors (InvalidStatus, InvalidURI, ...)
            self.close()
            raise ConnectionError(f"the openpi server at {self.spec.url} refused the connection: {e}") from None
        try:
            meta = unpackb(first) if isinstance(first, bytes) else None
        except OpenpiError:
            meta = None
        self.metadata = meta if isinstance(meta, dict) else {}

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def healthy(self) -> bool:
        """Whether the openpi server is connected, or can be connected to again."""
        with self.lock:
            if self.conn is None:
                try:
                    self._connect()
                except ConnectionError:
                    return False
            return True

    def show_health(self, app: PolicyApp) -> None:
        """Make the app's ``GET /healthz`` answer 503 while the openpi server cannot be reached (so that whoever
        runs this process, the evaluator, sees the policy as gone rather than answering errors)."""
        ok = Reply(200, encode_body({"ok": True, "policy": self.spec.policy, "upstream": self.spec.url}, JSON), JSON)
        gone = error_reply(503, f"the openpi server at {self.spec.url} does not answer")
        app.routes["/healthz"] = ("GET", lambda request: ok if self.healthy() else gone)

    def info(self) -> PolicyInfo:
        s = self.spec
        first = s.camera_sizes.get(s.cameras[0]) if s.cameras else None
        return PolicyInfo(policy=s.policy, model=s.model or s.url, action_dim=s.action_dim, state_dim=s.state_dim,
                          horizon=self.horizon, meaning=s.meaning, gripper_dims=list(s.gripper_dims),
                          cameras=list(s.cameras), image_size=list(first or [224, 224]), controller=s.controller,
                          robot=s.robot, stateful=False, camera_sizes={k: list(v) for k, v in s.camera_sizes.items()})

    def reset(self) -> None:
        pass

    def session_state(self) -> None:
        return None

    def load_session_state(self, state: Any) -> None:  # noqa: ANN401 - nothing is kept
        pass

    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]:
        return [self.act(o) for o in observations]

    def message(self, obs: Observation) -> dict[str, Any]:
        """The openpi observation of ``obs``."""
        out: dict[str, Any] = {}
        for key, target in self.spec.keys.items():
            if target == "state":
                out[key] = np.asarray(obs.state, dtype=np.float32)
            elif target == "prompt":
                out[key] = obs.prompt
            else:
                out[key] = np.ascontiguousarray(obs.images[target], dtype=np.uint8)
        return out

    def act(self, obs: Observation) -> ActionChunk:
        frame = packb(self.message(obs))
        with self.lock:
            answer = self._exchange(frame)
        if isinstance(answer, str):  # openpi's servers send their error as text, then close
            with self.lock:
                self.close()
            raise RuntimeError(f"the openpi server answered an error: {answer.strip()[-500:]}")
        return self.chunk(unpackb(answer))

    def _exchange(self, frame: bytes) -> bytes | str:
        from websockets.exceptions import ConnectionClosed

        for attempt in (0, 1):
            if self.conn is None:
                self._connect()
            try:
                self.conn.send(frame)
                return self.conn.recv(timeout=self.spec.timeout_s)
            except ConnectionClosed:  # closed after an earlier error, or restarted: one fresh connection
                self.close()
                if attempt:
                    raise ConnectionError(f"the openpi server at {self.spec.url} closed the connection") from None
            except TimeoutError:
                self.close()
                raise TimeoutError(f"the openpi server at {self.spec.url} gave no answer within "
                                   f"{self.spec.timeout_s:g} s") from None
        raise AssertionError("unreachable")

    def chunk(self, answer: Any) -> ActionChunk:  # noqa: ANN401 - a decoded answer
        """An openpi answer -> the chunk of the spec's actions."""
        if not isinstance(answer, dict) or not isinstance(answer.get("actions"), np.ndarray):
            raise ValueError("the openpi server's answer has no 'actions' array")
        actions = answer["actions"]
        if actions.ndim == 1:
            actions = actions[None]
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise ValueError(f"the openpi server's actions have shape {list(actions.shape)}, [T, D] expected")
        if actions.shape[1] < self.spec.action_dim:
            raise ValueError(f"the openpi server's actions have {actions.shape[1]} dims, {self.spec.action_dim} "
                             f"are taken")
        return ActionChunk(np.array(actions[:, :self.spec.action_dim], dtype=np.float32), self.spec.meaning,
                           list(self.spec.gripper_dims))
