"""The inference server: the service's routes as one WSGI application, served by cheroot (a production HTTP/1.1
WSGI server: keep-alive connections watched by one selector thread, a fixed pool of request threads) in front
of one inference queue.

    server = PolicyServer(Policy.from_checkpoint("ckpt"), ServeConfig(port=8000)).start()   # background thread
    ...; server.shutdown()

Request threads (``threads`` of them; idle keep-alive connections hold none) read and validate requests
(``/process_frame``'s multipart body with the ``multipart`` library's strict push parser, see
:func:`~dexvla.serve.protocol.parse_form`), decode images and answer errors; only valid observations reach the
:class:`InferenceQueue`, whose single worker owns the model. With ``max_batch > 1`` the worker takes every
request waiting (up to ``max_batch``, waiting at most ``batch_wait_ms`` for more) and runs them as one batch.
Stateful policies (MemoryVLA) keep one episode state per session (the ``session`` field, the ``X-Session-Id``
header, or else the client's address) and run one request at a time, swapping the session's state in.

Routes: ``POST /process_frame`` (Dexbotic), ``POST /v1/act`` (JSON or msgpack), ``GET /v1/info``,
``GET /healthz``. Every error the application answers is a JSON ``{"error": message}`` with a 4xx status (5xx
when the policy itself fails); what the HTTP server refuses before the application sees it (a malformed request
line or header, a header block over its limit) is cheroot's plain-text 4xx. Either way the server keeps serving.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
import weakref
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from typing import Any, Callable, ClassVar, Iterable, NamedTuple, Protocol

import numpy as np

from ..policies.types import ActionChunk, Observation, PolicyInfo
from .protocol import JSON, MSGPACK_TYPES, ActRequest, Limits, RequestError, decode_body, encode_body, \
    parse_act, parse_process_frame

log = logging.getLogger("dexvla.serve")
DEFAULT_PORT = 8000
MAX_SESSIONS = 1024
MAX_HEADER_BYTES = 64 * 1024  # request line + headers
READ_BYTES = 256 * 1024  # one read from a connection (cheroot's default is 8 KiB), of a chunked or refused body
DRAIN_BYTES = 256 * 1024 * 1024  # how much of a refused body is read after the 413 (see _Answer)
DRAIN_S = 5.0
STATUS = {s.value: f"{s.value} {s.phrase}" for s in HTTPStatus}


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
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0: any free port
    token: str = ""  # bearer token; "" = no authentication
    threads: int = 16  # requests served at once (at least max_batch); idle keep-alive connections hold no thread
    max_connections: int = 256  # keep-alive connections kept open; past it an answer closes its connection
    max_batch: int = 1  # >1: dynamic batching of concurrent requests
    batch_wait_ms: float = 2.0
    idle_timeout_s: float = 60.0  # a connection that sends nothing this long is closed
    limits: Limits = field(default_factory=Limits)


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


class Reply(NamedTuple):
    status: int
    body: bytes
    content_type: str = JSON


class _Request:
    """What the routes read from a WSGI environ."""

    __slots__ = ("environ", "method", "path", "peer", "body", "unread")

    def __init__(self, environ: dict[str, Any]):
        self.environ = environ
        self.method = environ.get("REQUEST_METHOD", "")
        self.path = environ.get("PATH_INFO", "") or "/"
        self.peer = environ.get("REMOTE_ADDR", "")
        self.body: bytes | None = None
        self.unread = 0  # bytes of a refused body still to come (read after the answer, see _Answer)

    def header(self, name: str) -> str:
        return self.environ.get("HTTP_" + name.upper().replace("-", "_"), "")

    @property
    def content_type(self) -> str:
        return self.environ.get("CONTENT_TYPE", "")

    @property
    def mimetype(self) -> str:
        return self.content_type.split(";", 1)[0].strip().lower()

    @property
    def chunked(self) -> bool:
        return "chunked" in self.header("transfer-encoding").lower()


class _Answer(list):
    """A WSGI body that, once written (the server calls ``close``), reads and drops the rest of a refused request
    body: at most ``DRAIN_BYTES``, for at most ``DRAIN_S``. A server that closes a connection with unread data
    resets it, and a client still sending (``requests`` sends the whole body before it reads) would get that
    reset instead of the 413; answering first serves the clients that wait for the answer too."""

    def __init__(self, body: bytes, request: _Request):
        super().__init__([body])
        self.request = request

    def close(self) -> None:
        stream, left = self.request.environ["wsgi.input"], min(self.request.unread, DRAIN_BYTES)
        deadline = time.monotonic() + DRAIN_S
        try:
            while left > 0 and time.monotonic() < deadline and (got := len(stream.read(min(left, READ_BYTES)))):
                left -= got
        except (OSError, ValueError):
            pass


class PolicyApp:
    """The service as a WSGI application: the routes and the inference queue, no sockets. :class:`PolicyServer`
    serves it on cheroot; any other WSGI server can mount it too (``close()`` it after)."""

    def __init__(self, policy: Servable, config: ServeConfig | None = None):
        self.policy = policy
        self.config = config or ServeConfig()
        self.info = policy.info()
        self.info_json = asdict(self.info)
        self.routes: dict[str, tuple[str, Callable[[_Request], Reply]]] = {
            "/healthz": ("GET", self._healthz), "/v1/info": ("GET", self._info),
            "/v1/act": ("POST", self._act), "/process_frame": ("POST", self._process_frame)}
        self.queue = InferenceQueue(policy, self.config.max_batch, self.config.batch_wait_ms)

    def close(self) -> None:
        """Finish the jobs already queued, then stop the inference worker."""
        self.queue.close()

    def __call__(self, environ: dict[str, Any], start_response: Callable) -> Iterable[bytes]:
        request = _Request(environ)
        try:
            status, body, ctype = self._route(request)
        except RequestError as e:
            status, body, ctype = _error(e.status, e.message)
        except Exception as e:  # the policy failed on a valid request
            log.exception("%s %s failed", request.method, request.path)
            status, body, ctype = _error(500, f"policy failed: {type(e).__name__}: {e}")
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s %s %s -> %d (%s bytes in, %d out)", request.peer, request.method, request.path, status,
                      environ.get("CONTENT_LENGTH") or "?", len(body))
        start_response(STATUS.get(status, f"{status} Error"), [("Content-Type", ctype),
                                                               ("Content-Length", str(len(body)))])
        return _Answer(body, request) if request.unread else [body]

    def _route(self, request: _Request) -> Reply:
        limit = self.config.limits.max_request_bytes
        length = request.environ.get("CONTENT_LENGTH", "")
        if length and not (length.isascii() and length.isdigit()):
            raise RequestError(400, f"Content-Length {length[:40]!r} is not a number")
        if length and request.chunked:
            raise RequestError(400, "both Transfer-Encoding and Content-Length given")
        if length and int(length) > limit:  # refused before a byte of it is read
            request.unread = int(length)
            raise RequestError(413, f"request body of {length} bytes exceeds the limit of {limit}")
        if request.chunked:  # read now: a chunked body left unread would be taken for the next request
            request.body = self._read_body(request)
        if request.path not in self.routes:
            raise RequestError(404, f"no route {request.path}; routes: {', '.join(self.routes)}")
        method, handler = self.routes[request.path]
        if request.method != method:
            raise RequestError(405, f"{request.path} takes {method}, not {request.method}")
        if self.config.token and request.path != "/healthz":
            if request.header("authorization") != f"Bearer {self.config.token}":
                raise RequestError(401, "missing or wrong bearer token (header 'Authorization: Bearer TOKEN')")
        if method == "POST" and not length and not request.chunked:
            raise RequestError(411, "a POST needs a Content-Length")
        return handler(request)

    def _read_body(self, request: _Request) -> bytes:
        """The whole body (its size already checked against the limit when declared)."""
        if request.body is not None:
            return request.body
        stream, limit = request.environ["wsgi.input"], self.config.limits.max_request_bytes
        try:
            if not request.chunked:
                n = int(request.environ.get("CONTENT_LENGTH") or 0)
                data = stream.read(n) if n else b""
                if len(data) < n:
                    raise RequestError(400, f"request body cut off: {len(data)} of {n} bytes arrived")
                return data
            chunks, size = [], 0
            while chunk := stream.read(READ_BYTES):
                size += len(chunk)
                if size > limit:
                    request.unread = DRAIN_BYTES
                    raise RequestError(413, f"request body exceeds the limit of {limit} bytes")
                chunks.append(chunk)
            return b"".join(chunks)
        except ValueError as e:  # cheroot's chunked reader on bad framing
            raise RequestError(400, f"malformed chunked body ({e})") from None
        except socket.timeout:
            raise RequestError(408, "the request body stopped arriving") from None
        except OSError as e:
            raise RequestError(400, f"the request body could not be read ({e})") from None

    def _healthz(self, request: _Request) -> Reply:
        return _json({"ok": True, "policy": self.info.policy})

    def _info(self, request: _Request) -> Reply:
        return _json(self.info_json)

    def _session(self, request: _Request, given: str = "") -> str:
        return given or request.header("x-session-id") or request.peer

    def _process_frame(self, request: _Request) -> Reply:
        if request.mimetype != "multipart/form-data":
            raise RequestError(415, f"/process_frame takes multipart/form-data, not {request.mimetype or 'nothing'}")
        req = parse_process_frame(self._read_body(request), request.content_type, self.config.limits)
        if len(req.images) != len(self.info.cameras):
            raise RequestError(400, f"{len(req.images)} image(s) sent, the policy takes {len(self.info.cameras)} "
                                    f"({', '.join(self.info.cameras)}, in that order)")
        req.images = dict(zip(self.info.cameras, req.images))
        chunk, _ = self._run(req, self._session(request))
        return _json({"response": chunk.actions.tolist()})

    def _act(self, request: _Request) -> Reply:
        kind = request.mimetype or JSON
        req = parse_act(decode_body(self._read_body(request), kind), self.config.limits,
                        b64=kind not in MSGPACK_TYPES)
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
        obs = Observation(images=dict(req.images), state=state, prompt=req.prompt, step=req.step)
        return self.queue.submit(obs, req.reset, session)


def _json(obj: Any, status: int = 200) -> Reply:
    return Reply(status, encode_body(obj, JSON), JSON)


def _error(status: int, message: str) -> Reply:
    return _json({"error": message}, status)


class PolicyServer:
    """:class:`PolicyApp` on cheroot, bound at construction (``OSError`` when the address is taken)."""

    live: ClassVar[weakref.WeakSet] = weakref.WeakSet()  # servers of this process (tests stop them by it)

    def __init__(self, policy: Servable, config: ServeConfig | None = None):
        self.config = config or ServeConfig()
        self.app = PolicyApp(policy, self.config)
        try:
            self.http = _Cheroot(self.app, self.config)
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

    def start(self) -> PolicyServer:
        """Serve on a background thread; returns at once."""
        self.thread = threading.Thread(target=self.http.serve, name="dexvla-server", daemon=True)
        self.thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve until Ctrl-C / SIGTERM (from the main thread) or :meth:`shutdown` (from another)."""
        import signal

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=self.http.stop).start())
        log.info("serving %s (%s) on %s", self.info.policy, self.info.model, self.url)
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


# ---------------------------------------------------------------------------------------------- HTTP servers
class _Cheroot:
    """cheroot's WSGI server: a selector thread watches idle keep-alive connections and hands readable ones to
    a fixed pool of request threads; TCP_NODELAY on the listening socket (accepted sockets inherit it)."""

    def __init__(self, app: Callable, cfg: ServeConfig):
        from cheroot import server, wsgi

        class Connection(server.HTTPConnection):
            rbufsize = READ_BYTES  # a 224x224 PNG form arrives in one read (cheroot's default: 8 KiB reads)

        threads = max(1, cfg.threads, cfg.max_batch)
        self.server = wsgi.Server((cfg.host, cfg.port), app, numthreads=threads, max=threads,
                                  request_queue_size=128, timeout=cfg.idle_timeout_s, shutdown_timeout=5,
                                  server_name="dexvla")
        self.server.ConnectionClass = Connection
        self.server.max_request_header_size = MAX_HEADER_BYTES
        self.server.max_request_body_size = 0  # the application refuses oversized bodies, with a JSON answer
        self.server.keep_alive_conn_limit = max(1, cfg.max_connections)
        self.server.expiration_interval = 0.1  # how long stop() may wait for the selector loop
        self.server.error_log = _cheroot_log
        _in_daemon_thread(self.server.prepare)  # binds; its threads are daemons, as their creator is

    @property
    def port(self) -> int:
        return self.server.bind_addr[1]

    def serve(self) -> None:
        self.server.serve()

    def stop(self) -> None:
        self.server.stop()


def _cheroot_log(msg: str = "", level: int = 20, traceback: bool = False) -> None:
    log.log(level, "cheroot: %s", msg, exc_info=traceback)


def _in_daemon_thread(fn: Callable[[], None]) -> None:
    """Run ``fn`` on a daemon thread and wait for it (threads it starts are daemons too, so a server nobody
    stopped never holds the process up at exit); its exception is raised here."""
    error: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller
            error.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join()
    if error:
        raise error[0]
