"""The inference server: a policy behind HTTP/1.1 (:mod:`dexvla.serve.httpd`: keep-alive connections, one
thread each) and one inference queue.

    server = PolicyServer(Policy.from_checkpoint("ckpt"), port=8000).start()   # background thread
    ...; server.shutdown()

Connection threads (at most ``threads`` connections at once) parse and validate requests (``/process_frame``'s
multipart body with :mod:`dexvla.serve.multipart`), decode images and answer errors; only valid observations
reach the :class:`InferenceQueue`, whose single worker owns the model. With ``max_batch > 1`` the worker takes
every request waiting (up to ``max_batch``, waiting at most ``batch_wait_ms`` for more) and runs them as one
batch. Stateful policies (MemoryVLA) keep one episode
state per session (the ``session`` field, the ``X-Session-Id`` header, or else the client's address) and run
one request at a time, swapping the session's state in.

Routes: ``POST /process_frame`` (Dexbotic), ``POST /v1/act`` (JSON or msgpack), ``GET /v1/info``,
``GET /healthz``. Every error is a JSON ``{"error": message}`` with a 4xx status (5xx when the policy
itself fails); the server keeps serving.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import weakref
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from ..policies.types import ActionChunk, Observation, PolicyInfo
from .httpd import HttpReply, HttpRequest, HttpServer
from .protocol import JSON, MSGPACK_TYPES, ActRequest, Limits, RequestError, decode_body, encode_body, \
    parse_act, parse_process_frame

log = logging.getLogger("dexvla.serve")
DEFAULT_PORT = 8000
MAX_SESSIONS = 1024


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
    threads: int = 64  # connections served at once (each keep-alive client holds one, with its thread)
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


class PolicyServer:
    live: ClassVar[weakref.WeakSet] = weakref.WeakSet()  # servers of this process (tests stop them by it)

    def __init__(self, policy: Servable, config: ServeConfig | None = None):
        self.policy = policy
        self.config = config or ServeConfig()
        self.info = policy.info()
        self.info_json = asdict(self.info)
        self.http = HttpServer(self.config.host, self.config.port, self._handle, self.config.threads,
                               self.config.idle_timeout_s, self.config.limits.max_request_bytes)
        self.queue = InferenceQueue(policy, self.config.max_batch, self.config.batch_wait_ms)
        self.thread: threading.Thread | None = None
        PolicyServer.live.add(self)

    @property
    def port(self) -> int:
        return self.http.port

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "") else "127.0.0.1"
        return f"http://{host}:{self.port}"

    def start(self) -> PolicyServer:
        """Serve on a background thread; returns at once."""
        self.thread = threading.Thread(target=self.http.serve_forever, name="dexvla-server", daemon=True)
        self.thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve until Ctrl-C / SIGTERM (from the main thread) or :meth:`shutdown` (from another)."""
        import signal

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=self.http.shutdown).start())
        log.info("serving %s (%s) on %s", self.info.policy, self.info.model, self.url)
        try:
            self.http.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def shutdown(self) -> None:
        self.http.shutdown()
        if self.thread is not None:
            self.thread.join(timeout=10)
        self.close()

    def close(self) -> None:
        self.http.server_close()
        self.queue.close()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    # ------------------------------------------------------------------ requests
    def _handle(self, request: HttpRequest) -> HttpReply:
        try:
            return self._route(request)
        except RequestError as e:
            return _error(e.status, e.message)
        except Exception as e:  # the policy failed on a valid request
            return _error(500, f"policy failed: {type(e).__name__}: {e}")

    def _route(self, request: HttpRequest) -> HttpReply:
        routes = {"/healthz": ("GET", self._healthz), "/v1/info": ("GET", self._info),
                  "/v1/act": ("POST", self._act), "/process_frame": ("POST", self._process_frame)}
        if request.path not in routes:
            raise RequestError(404, f"no route {request.path}; routes: {', '.join(routes)}")
        method, handler = routes[request.path]
        if request.method != method:
            raise RequestError(405, f"{request.path} takes {method}, not {request.method}")
        if self.config.token and request.path != "/healthz":
            if request.headers.get("authorization", "") != f"Bearer {self.config.token}":
                raise RequestError(401, "missing or wrong bearer token (header 'Authorization: Bearer TOKEN')")
        if method == "POST" and "content-length" not in request.headers and "transfer-encoding" not in request.headers:
            raise RequestError(411, "a POST needs a Content-Length")
        return handler(request)

    def _healthz(self, request: HttpRequest) -> HttpReply:
        return _json({"ok": True, "policy": self.info.policy})

    def _info(self, request: HttpRequest) -> HttpReply:
        return _json(self.info_json)

    def _session(self, request: HttpRequest, given: str = "") -> str:
        return given or request.headers.get("x-session-id", "") or request.peer

    def _process_frame(self, request: HttpRequest) -> HttpReply:
        if not request.mimetype.startswith("multipart/form-data"):
            raise RequestError(415, f"/process_frame takes multipart/form-data, not {request.mimetype or 'nothing'}")
        req = parse_process_frame(request.body, request.headers["content-type"], self.config.limits)
        if len(req.images) != len(self.info.cameras):
            raise RequestError(400, f"{len(req.images)} image(s) sent, the policy takes {len(self.info.cameras)} "
                                    f"({', '.join(self.info.cameras)}, in that order)")
        req.images = dict(zip(self.info.cameras, req.images))
        chunk, _ = self._run(req, self._session(request))
        return _json({"response": chunk.actions.tolist()})

    def _act(self, request: HttpRequest) -> HttpReply:
        kind = request.mimetype or JSON
        req = parse_act(decode_body(request.body, kind), self.config.limits, b64=kind not in MSGPACK_TYPES)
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
        return HttpReply(200, encode_body(body, out), out)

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


def _json(obj: Any, status: int = 200) -> HttpReply:
    return HttpReply(status, encode_body(obj, JSON), JSON)


def _error(status: int, message: str) -> HttpReply:
    return _json({"error": message}, status)
