"""The inference server: the service's routes (:class:`PolicyApp`) in front of one inference queue, served by the
asyncio + httptools transport (:mod:`dexvla.serve.transport`: requests received whole without holding a thread, under a
deadline, then handled on a bounded pool of request threads).

    server = PolicyServer(Policy.from_checkpoint("ckpt"), ServeConfig(port=8000)).start()   # background thread
    ...; server.shutdown()

Request threads (``threads`` of them; idle keep-alive connections and clients still sending hold none) validate
requests (``/process_frame``'s multipart body with the ``multipart`` library's strict push parser, see
:func:`~dexvla.serve.protocol.parse_form`), decode images and answer errors; only valid observations reach the
:class:`InferenceQueue`, whose single worker owns the model. With ``max_batch > 1`` the worker takes every
request waiting (up to ``max_batch``, waiting at most ``batch_wait_ms`` for more) and runs them as one batch.
Stateful policies (MemoryVLA) keep one episode state per session (the ``session`` field, the ``X-Session-Id``
header, or else the client's address) and run one request at a time, swapping the session's state in.

Routes: ``POST /process_frame`` (Dexbotic), ``POST /v1/act`` (JSON or msgpack), ``GET /v1/info``,
``GET /healthz``. With a token set, every route but ``/healthz`` answers 401 before anything else. Every error
is a JSON ``{"error": message}`` with a 4xx status (5xx when the policy itself fails); the server keeps serving.
"""

from __future__ import annotations

import hmac
import logging
import queue
import signal
import threading
import time
import weakref
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, ClassVar, Protocol

import numpy as np

from ..config import InferenceConfig
from ..policies.types import ActionChunk, Observation, PolicyInfo
from .protocol import JSON, MSGPACK_TYPES, ActRequest, Limits, RequestError, decode_body, encode_body, \
    parse_act, parse_process_frame
from .transport import Head, HttpServer, Reply, Request, TransportConfig, error_reply

log = logging.getLogger("dexvla.serve")
MAX_SESSIONS = 1024
_INFERENCE = InferenceConfig()  # the defaults ServeConfig shares with an Exp's inference section


class Servable(Protocol):
    """What the server runs: a checkpoint's ``Policy`` or a scripted/baseline policy."""

    stateful: bool

    def info(self) -> PolicyInfo: ...
    def reset(self) -> None: ...
    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]: ...
    def session_state(self) -> Any: ...
    def load_session_state(self, state: Any) -> None: ...


@dataclass
class ServeConfig:
    """How ``dexvla serve`` serves.

    Args:
        host: address to bind (127.0.0.1: this machine only).
        port: port to bind; 0 takes any free one.
        token: bearer token every route but ``/healthz`` requires; "" serves without authentication.
        threads: requests handled at once (at least ``max_batch``); idle connections and clients still sending
            hold none.
        max_connections: open connections kept alive; past it an answer closes its connection.
        max_batch: >1 batches up to this many concurrent requests into one model call.
        batch_wait_ms: how long a batch waits to fill.
        idle_timeout_s: a keep-alive connection that starts no request this long is closed.
        request_timeout_s: a request's head and body must arrive within this many seconds of its first byte
            (408 and closed otherwise), so slow senders cannot hold the server.
        limits: what one request may hold (sizes, images, pixels).
    """

    host: str = _INFERENCE.host
    port: int = _INFERENCE.port
    token: str = _INFERENCE.token
    threads: int = 16
    max_connections: int = 256
    max_batch: int = _INFERENCE.max_batch
    batch_wait_ms: float = _INFERENCE.batch_wait_ms
    idle_timeout_s: float = 60.0
    request_timeout_s: float = 30.0
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        for name in ("threads", "max_connections", "max_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServeConfig.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("idle_timeout_s", "request_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ServeConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"ServeConfig.port must be in 0..65535, got {self.port}")

    def transport(self) -> TransportConfig:
        return TransportConfig(host=self.host, port=self.port, threads=max(self.threads, self.max_batch),
                               max_connections=self.max_connections, idle_timeout_s=self.idle_timeout_s,
                               request_timeout_s=self.request_timeout_s,
                               max_body_bytes=self.limits.max_request_bytes)


@dataclass
class _Job:
    obs: Observation
    reset: bool
    session: str
    future: Future
    queued: float = field(default_factory=time.perf_counter)


class InferenceQueue:
    """One worker thread that owns the policy; ``submit`` blocks until the job's chunk is ready."""

    def __init__(self, policy: Servable, max_batch: int = 1, batch_wait_ms: float = 2.0):
        self.policy = policy
        self.stateful = bool(getattr(policy, "stateful", False))
        self.max_batch = 1 if self.stateful else max(1, max_batch)
        self.wait_s = batch_wait_ms / 1000.0
        self.jobs: queue.Queue[_Job | None] = queue.Queue()
        self.sessions: OrderedDict[str, Any] = OrderedDict()
        self.current: str | None = None
        self.batches = 0
        self.lock = threading.Lock()
        self.closed = False
        self.thread = threading.Thread(target=self._run, name="dexvla-inference", daemon=True)
        self.thread.start()

    def submit(self, obs: Observation, reset: bool, session: str) -> tuple[ActionChunk, dict[str, float]]:
        job = _Job(obs, reset, session, Future())
        with self.lock:
            if self.closed:
                raise RequestError(503, "the server is shutting down")
            self.jobs.put(job)
        return job.future.result()

    def close(self) -> None:
        """Finish the jobs already queued, then stop the worker."""
        with self.lock:
            if not self.closed:
                self.closed = True
                self.jobs.put(None)
        self.thread.join(timeout=10)

    def _gather(self, first: _Job) -> list[_Job]:
        batch = [first]
        deadline = time.perf_counter() + self.wait_s
        while len(batch) < self.max_batch:
            timeout = deadline - time.perf_counter()
            try:
                job = self.jobs.get(timeout=timeout) if timeout > 0 else self.jobs.get_nowait()
            except queue.Empty:
                break
            if job is None:
                self.jobs.put(None)
                break
            batch.append(job)
        return batch

    def _switch(self, job: _Job) -> None:
        """Stateful policies: park the running session's state and load the job's (fresh on reset)."""
        if self.current is not None and self.current != job.session:
            self.sessions[self.current] = self.policy.session_state()
            self.sessions.move_to_end(self.current)
            while len(self.sessions) > MAX_SESSIONS:
                self.sessions.popitem(last=False)
        if job.reset:
            self.sessions.pop(job.session, None)
            self.policy.reset()
        elif self.current != job.session:
            self.policy.load_session_state(self.sessions.pop(job.session, None))
        self.current = job.session

    def _run(self) -> None:
        while True:
            first = self.jobs.get()
            if first is None:
                return
            batch = [first] if self.max_batch == 1 else self._gather(first)
            start = time.perf_counter()
            try:
                if self.stateful:
                    self._switch(first)
                chunks = self.policy.act_batch([j.obs for j in batch])
                if len(chunks) != len(batch):
                    raise RuntimeError(f"the policy answered {len(chunks)} chunks for {len(batch)} observations")
            except Exception as e:  # the policy failed: each waiting request gets the error, the worker lives on
                log.exception("policy failed on a batch of %d", len(batch))
                for j in batch:
                    j.future.set_exception(e)
                continue
            done = time.perf_counter()
            self.batches += 1
            for j, c in zip(batch, chunks):
                j.future.set_result((c, {"queue_ms": 1000 * (start - j.queued), "model_ms": 1000 * (done - start),
                                         "batch": len(batch)}))


class PolicyApp:
    """The service's routes and its inference queue, no sockets: :class:`~dexvla.serve.transport.HttpServer`
    serves it (``admit`` on the head, ``handle`` on the whole request); ``close()`` it after."""

    def __init__(self, policy: Servable, config: ServeConfig | None = None):
        self.policy = policy
        self.config = config or ServeConfig()
        self.info = policy.info()
        # what does not change while serving is encoded once, not per request
        self._bearer = f"Bearer {self.config.token}".encode()
        self._healthz_reply = _json({"ok": True, "policy": self.info.policy})
        self._info_reply = _json(asdict(self.info))
        self.limits = self.config.limits.for_images([self.info.image_size, *self.info.camera_sizes.values()])
        self.routes: dict[str, tuple[str, Callable[[Request], Reply]]] = {
            "/healthz": ("GET", self._healthz), "/v1/info": ("GET", self._info),
            "/v1/act": ("POST", self._act), "/process_frame": ("POST", self._process_frame)}
        self.queue = InferenceQueue(policy, self.config.max_batch, self.config.batch_wait_ms)

    def close(self) -> None:
        """Finish the jobs already queued, then stop the inference worker."""
        self.queue.close()

    def admit(self, head: Head) -> Reply | None:
        """The refusals judged from the head alone, before a byte of the body is read: authentication first (so
        an unauthenticated caller learns nothing of routes or limits), then framing, size, route and method."""
        try:
            self._admit(head)
        except RequestError as e:
            return error_reply(e.status, e.message)
        return None

    def _admit(self, head: Head) -> None:
        if self.config.token and head.path != "/healthz":
            given = head.count("authorization")
            if given > 1:
                raise RequestError(401, "two Authorization headers; send one 'Authorization: Bearer TOKEN'")
            if not hmac.compare_digest(head.header("authorization").encode("latin-1"), self._bearer):
                raise RequestError(401, "missing or wrong bearer token (header 'Authorization: Bearer TOKEN')")
        limit = self.limits.max_request_bytes
        length = head.header("content-length")
        if length and head.chunked:
            raise RequestError(400, "both Transfer-Encoding and Content-Length given")
        if length and int(length) > limit:  # refused before a byte of it is read
            raise RequestError(413, f"request body of {length} bytes exceeds the limit of {limit}")
        if head.path not in self.routes:
            raise RequestError(404, f"no route {head.path}; routes: {', '.join(self.routes)}")
        method, _ = self.routes[head.path]
        if head.method != method:
            raise RequestError(405, f"{head.path} takes {method}, not {head.method}")
        if method == "POST" and not length and not head.chunked:
            raise RequestError(411, "a POST needs a Content-Length")

    def handle(self, request: Request) -> Reply:
        """The answer to an admitted request: a route's, or a JSON error (4xx for the request, 500 for the policy)."""
        head = request.head
        try:
            reply = self.routes[head.path][1](request)
        except RequestError as e:
            reply = error_reply(e.status, e.message)
        except Exception as e:  # the policy failed on a valid request
            log.exception("%s %s failed", head.method, head.path)
            reply = error_reply(500, f"policy failed: {type(e).__name__}: {e}")
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s %s %s -> %d (%d bytes in, %d out)", head.peer, head.method, head.path, reply.status,
                      len(request.body), len(reply.body))
        return reply

    def _healthz(self, request: Request) -> Reply:
        return self._healthz_reply

    def _info(self, request: Request) -> Reply:
        return self._info_reply

    def _session(self, request: Request, given: str = "") -> str:
        return given or request.head.header("x-session-id") or request.head.peer

    def _process_frame(self, request: Request) -> Reply:
        head = request.head
        if head.mimetype != "multipart/form-data":
            raise RequestError(415, f"/process_frame takes multipart/form-data, not {head.mimetype or 'nothing'}")
        req = parse_process_frame(request.body, head.content_type, self.limits)
        if len(req.images) != len(self.info.cameras):
            raise RequestError(400, f"{len(req.images)} image(s) sent, the policy takes {len(self.info.cameras)} "
                                    f"({', '.join(self.info.cameras)}, in that order)")
        req.images = dict(zip(self.info.cameras, req.images))
        chunk, _ = self._run(req, self._session(request))
        return _json({"response": chunk.actions.tolist()})

    def _act(self, request: Request) -> Reply:
        kind = request.head.mimetype or JSON
        req = parse_act(decode_body(request.body, kind), self.limits, b64=kind not in MSGPACK_TYPES)
        missing = [c for c in self.info.cameras if c not in req.images]
        if missing:
            raise RequestError(400, f"field 'images' lacks camera(s) {', '.join(missing)}; the policy takes "
                                    f"{', '.join(self.info.cameras)}")
        t0 = time.perf_counter()
        chunk, timings = self._run(req, self._session(request, req.session))
        timings["total_ms"] = 1000 * (time.perf_counter() - t0)
        body = {"actions": chunk.actions.tolist(), "meaning": chunk.meaning, "gripper_dims": list(chunk.gripper_dims),
                "horizon": int(chunk.actions.shape[0]), "timings": timings}
        out = MSGPACK_TYPES[0] if kind in MSGPACK_TYPES else JSON
        return Reply(200, encode_body(body, out), out)

    def _run(self, req: ActRequest, session: str) -> tuple[ActionChunk, dict[str, float]]:
        state = req.state
        if state is None:
            if self.info.state_dim:
                raise RequestError(400, f"the policy needs the robot state ({self.info.state_dim} numbers)")
            state = np.zeros(0, np.float32)
        elif state.shape[0] != self.info.state_dim:
            raise RequestError(400, f"state has {state.shape[0]} values, the policy takes {self.info.state_dim}")
        if req.prefix is not None:
            if not self.info.rtc:
                raise RequestError(400, f"field 'prefix': the policy ({self.info.policy}) does not do real-time "
                                        f"chunking; drop it (clients: the async_blend scheme)")
            k, d = req.prefix.shape
            if k > self.info.horizon or d != self.info.action_dim:
                raise RequestError(400, f"field 'prefix' is {k} x {d}: at most {self.info.horizon} rows (the "
                                        f"horizon) of {self.info.action_dim} actions expected")
        obs = Observation(images=dict(req.images), state=state, prompt=req.prompt, step=req.step, prefix=req.prefix,
                          delay=req.delay)
        return self.queue.submit(obs, req.reset, session)


def _json(obj: Any, status: int = 200) -> Reply:
    return Reply(status, encode_body(obj, JSON), JSON)


class PolicyServer:
    """:class:`PolicyApp` on :class:`~dexvla.serve.transport.HttpServer`, bound at construction (``OSError`` when
    the address is taken)."""

    live: ClassVar[weakref.WeakSet] = weakref.WeakSet()  # servers of this process (tests stop them by it)

    def __init__(self, policy: Servable, config: ServeConfig | None = None):
        self.config = config or ServeConfig()
        self.app = PolicyApp(policy, self.config)
        try:
            self.http = HttpServer(self.app, self.config.transport())
        except BaseException:
            self.app.close()
            raise
        self.thread: threading.Thread | None = None
        PolicyServer.live.add(self)

    @property
    def policy(self) -> Servable:
        return self.app.policy

    @property
    def info(self) -> PolicyInfo:
        return self.app.info

    @property
    def queue(self) -> InferenceQueue:
        return self.app.queue

    @property
    def port(self) -> int:
        return self.http.port

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "") else "127.0.0.1"
        return f"http://{host}:{self.port}"

    @property
    def serving_line(self) -> str:
        """``serving POLICY (MODEL) on URL``: what the command lines print once, on stdout, before serving (a
        launcher waits for it; :meth:`serve_forever` itself says nothing)."""
        return f"serving {self.info.policy} ({self.info.model}) on {self.url}"

    def start(self) -> PolicyServer:
        """Serve on a background thread; returns at once."""
        self.thread = threading.Thread(target=self.http.serve, name="dexvla-server", daemon=True)
        self.thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve until Ctrl-C / SIGTERM (from the main thread) or :meth:`shutdown` (from another)."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=self.http.stop).start())
        try:
            self.http.serve()
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def shutdown(self) -> None:
        """Stop accepting, answer the requests in progress, close every connection, stop the inference worker."""
        self.close()
        if self.thread is not None:
            self.thread.join(timeout=10)

    def close(self) -> None:
        self.http.stop()
        self.app.close()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()
