"""A small HTTP/1.1 server for the inference service: keep-alive connections, each served by one thread (threads
are reused across connections), each request read into one buffer and each answer written with one ``sendall``.

    server = HttpServer("127.0.0.1", 0, handler, max_connections=64, idle_timeout_s=60, max_body_bytes=2**25)
    threading.Thread(target=server.serve_forever).start(); ...; server.shutdown(); server.server_close()

``handler(HttpRequest) -> HttpReply`` sees whole requests only: the head is parsed here (request line, headers,
``Content-Length`` or ``Transfer-Encoding: chunked``, ``Expect: 100-continue``, keep-alive), the body is read in
full and bounded by ``max_body_bytes``. What the transport refuses (malformed head, oversized head or body, bad
chunked framing) is answered here with a JSON ``{"error": message}`` 4xx and the connection closed; a client that
goes away mid-request costs its connection only. Every accepted socket gets ``TCP_NODELAY``. At
``max_connections`` the longest-idle keep-alive connection is closed to make room (clients reconnect); when
none is idle the newcomer is answered 503.
"""

from __future__ import annotations

import json
import logging
import queue
import selectors
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from email.utils import formatdate
from http import HTTPStatus
from typing import Callable

log = logging.getLogger("dexvla.serve")

MAX_HEAD_BYTES = 64 * 1024  # request line + headers
MAX_HEADERS = 100
MAX_CHUNK_LINE = 1024
RECV_BYTES = 256 * 1024
DRAIN_S = 2.0  # after refusing a request, how long its unread body may keep arriving before the close
HEX_DIGITS = b"0123456789abcdefABCDEF"
REASONS = {s.value: s.phrase for s in HTTPStatus}
TOKEN = frozenset("!#$%&'*+-.^_`|~0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ")


@dataclass
class HttpRequest:
    method: str
    path: str  # percent-decoded, without the query
    query: str
    headers: dict[str, str]  # lower-case names; repeated headers joined with ", "
    body: bytearray
    peer: str  # the client's address (no port)

    @property
    def mimetype(self) -> str:
        return self.headers.get("content-type", "").split(";", 1)[0].strip().lower()


@dataclass
class HttpReply:
    status: int
    body: bytes
    content_type: str = "application/json"
    headers: list[tuple[str, str]] = field(default_factory=list)


class HttpError(Exception):
    """A request the transport refuses; the connection closes after the answer."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


class _Gone(Exception):
    """The client closed its end (or timed out) in the middle of a request."""


def error_reply(status: int, message: str) -> HttpReply:
    return HttpReply(status, json.dumps({"error": message}).encode())


# ------------------------------------------------------------------------------------------- the head
def parse_head(head: bytes, peer: str) -> tuple[HttpRequest, str]:
    """The request line and headers (``head`` without its final blank line) -> a request without its body and
    the HTTP version."""
    try:
        text = head.decode("latin-1")
    except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes any byte
        raise HttpError(400, "request head is not text") from None
    line, _, rest = text.partition("\r\n")
    method, target, version = _request_line(line)
    headers = _headers(rest.split("\r\n") if rest else [])
    path, _, query = target.partition("?")
    if "://" in path:  # absolute-form (a proxy's request): keep the path
        path = urllib.parse.urlsplit(path).path or "/"
    return HttpRequest(method, urllib.parse.unquote(path), query, headers, bytearray(), peer), version


def _request_line(line: str) -> tuple[str, str, str]:
    parts = line.split(" ")
    if len(parts) != 3 or not parts[0] or not set(parts[0]) <= TOKEN or not parts[1]:
        raise HttpError(400, f"malformed request line {line[:80]!r}")
    method, target, version = parts
    if version not in ("HTTP/1.1", "HTTP/1.0"):
        raise HttpError(505 if version.startswith("HTTP/") else 400, f"HTTP version {version[:20]!r} not supported")
    return method, target, version


def _headers(lines: list[str]) -> dict[str, str]:
    if len(lines) > MAX_HEADERS:
        raise HttpError(431, f"more than {MAX_HEADERS} headers")
    headers: dict[str, str] = {}
    for line in lines:
        name, sep, value = line.partition(":")
        if not sep or not name or not set(name) <= TOKEN:  # also refuses obsolete line folding
            raise HttpError(400, f"malformed header line {line[:80]!r}")
        key, value = name.lower(), value.strip(" \t")
        if key in headers:
            if key == "content-length" and headers[key] != value:
                raise HttpError(400, "conflicting Content-Length headers")
            if key != "content-length":
                value = f"{headers[key]}, {value}"
        headers[key] = value
    return headers


def keep_alive(headers: dict[str, str], version: str) -> bool:
    tokens = {t.strip().lower() for t in headers.get("connection", "").split(",")}
    return "keep-alive" in tokens if version == "HTTP/1.0" else "close" not in tokens


def content_length(headers: dict[str, str], max_body_bytes: int) -> int | None:
    """The declared body size (``None``: chunked); refuses what the server does not take."""
    te = headers.get("transfer-encoding")
    if te is not None:
        if "content-length" in headers:
            raise HttpError(400, "both Transfer-Encoding and Content-Length given")
        if te.strip().lower() != "chunked":
            raise HttpError(501, f"Transfer-Encoding {te[:40]!r} not supported (chunked is)")
        return None
    raw = headers.get("content-length", "0")
    if not raw.isdigit() or not raw.isascii():
        raise HttpError(400, f"Content-Length {raw[:40]!r} is not a number")
    n = int(raw)
    if n > max_body_bytes:
        raise HttpError(413, f"request body of {n} bytes exceeds the limit of {max_body_bytes}")
    return n


# ------------------------------------------------------------------------------------------- a connection
class _Connection:
    """One client socket and what has been received from it but not consumed yet."""

    def __init__(self, sock: socket.socket, peer: str, server: HttpServer):
        self.sock = sock
        self.peer = peer
        self.server = server
        self.buf = bytearray()
        self.idle_since: float | None = None  # set while waiting for the next request with nothing buffered
        self.evicted = False  # closed by the server while idle

    def evict(self) -> None:
        """Close an idle connection from another thread (the caller holds the server's lock)."""
        self.evicted = True
        _shut(self.sock)

    # ---- reading
    def _recv(self) -> bytes:
        data = self.sock.recv(RECV_BYTES)
        if not data:
            raise _Gone()
        return data

    def read_head(self) -> bytes | None:
        """The next request head (``None``: the client closed between requests)."""
        start = 0
        while True:
            end = self.buf.find(b"\r\n\r\n", start)
            if end > MAX_HEAD_BYTES:
                raise HttpError(431, f"request head exceeds {MAX_HEAD_BYTES} bytes")
            if end >= 0:
                head = bytes(self.buf[:end])
                del self.buf[:end + 4]
                return head
            if len(self.buf) > MAX_HEAD_BYTES:
                raise HttpError(431, f"request head exceeds {MAX_HEAD_BYTES} bytes")
            start = max(0, len(self.buf) - 3)
            data = self._recv_head()
            if data is None:
                return None
            if not data:
                if self.buf.strip():
                    raise _Gone()
                return None
            if not self.buf:
                data = data.lstrip(b"\r\n")  # stray empty lines between requests (RFC 9112, 2.2)
            self.buf += data

    def _recv_head(self) -> bytes | None:
        """More of a head. With nothing buffered the connection is idle meanwhile: the server may close it (at the
        connection limit, or shutting down). Idle marks and closes go under the server's lock, and data that
        arrives on a connection already closed by the server is never served, so a client whose request raced
        the close can safely send it again (``None``: end the connection)."""
        with self.server.lock:
            if self.server.closing and not self.buf:
                return None
            self.idle_since = None if self.buf else time.monotonic()
        try:
            data = self.sock.recv(RECV_BYTES)
        finally:
            with self.server.lock:
                self.idle_since = None
                evicted = self.evicted
        if evicted:
            raise _Gone()
        return data

    def read_exact(self, n: int) -> bytearray:
        out = bytearray(n)
        have = min(n, len(self.buf))
        out[:have] = self.buf[:have]
        del self.buf[:have]
        view = memoryview(out)
        while have < n:
            got = self.sock.recv_into(view[have:], min(n - have, RECV_BYTES))
            if not got:
                raise _Gone()
            have += got
        return out

    def read_line(self) -> bytes:
        while True:
            end = self.buf.find(b"\r\n")
            if end >= 0:
                line = bytes(self.buf[:end])
                del self.buf[:end + 2]
                return line
            if len(self.buf) > MAX_CHUNK_LINE:
                raise HttpError(400, "malformed chunked body: a size line is too long")
            self.buf += self._recv()

    def read_chunked(self, limit: int) -> bytearray:
        body = bytearray()
        while True:
            size_text = self.read_line().split(b";", 1)[0].strip(b" \t")
            if not size_text or size_text.strip(HEX_DIGITS) or len(size_text) > 16:
                raise HttpError(400, f"malformed chunked body: chunk size {size_text[:20]!r}")
            size = int(size_text, 16)
            if size == 0:
                while self.read_line():  # trailers, up to the blank line
                    pass
                return body
            if len(body) + size > limit:
                raise HttpError(413, f"request body exceeds the limit of {limit} bytes")
            body += self.read_exact(size)
            if self.read_exact(2) != b"\r\n":
                raise HttpError(400, "malformed chunked body: a chunk is not followed by CRLF")

    def read_body(self, req: HttpRequest, version: str) -> bytearray:
        n = content_length(req.headers, self.server.max_body_bytes)
        expect = req.headers.get("expect")
        if expect is not None:
            if expect.lower() != "100-continue":
                raise HttpError(417, f"Expect {expect[:40]!r} not supported")
            if version == "HTTP/1.1":
                self.sock.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")
        return self.read_chunked(self.server.max_body_bytes) if n is None else self.read_exact(n)

    # ---- writing
    def send(self, reply: HttpReply, close: bool) -> None:
        lines = [f"HTTP/1.1 {reply.status} {REASONS.get(reply.status, '')}", f"Date: {self.server.date()}",
                 "Server: dexvla", f"Content-Type: {reply.content_type}", f"Content-Length: {len(reply.body)}",
                 f"Connection: {'close' if close else 'keep-alive'}"]
        lines += [f"{k}: {v}" for k, v in reply.headers]
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + reply.body)

    def drain_and_close(self) -> None:
        """After a refusal: let the unread rest of the request arrive (so the client reads the answer instead of a
        reset), then close."""
        try:
            self.sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + DRAIN_S
            while (left := deadline - time.monotonic()) > 0:
                self.sock.settimeout(min(left, 0.2))
                if not self.sock.recv(RECV_BYTES):
                    break
        except OSError:
            pass

    # ---- the loop
    def serve(self) -> None:
        try:
            self.sock.settimeout(self.server.idle_timeout_s)
            if not self.server.admit(self):
                self.refuse_busy()
                return
            while self.serve_one():
                pass
        except (_Gone, OSError):
            pass  # the client went away or stayed silent too long: its connection ends here
        finally:
            self.server.forget(self)
            self.sock.close()

    def serve_one(self) -> bool:
        """One request and its answer; whether the connection stays open."""
        try:
            head = self.read_head()
            if head is None:
                return False
            req, version = parse_head(head, self.peer)
            req.body = self.read_body(req, version)
        except HttpError as e:
            log.debug("%s: refused a request: %d %s", self.peer, e.status, e.message)
            self.send(error_reply(e.status, e.message), close=True)
            self.drain_and_close()
            return False
        close = not keep_alive(req.headers, version) or self.server.closing
        self.send(self.server.respond(req), close)
        return not close

    def refuse_busy(self) -> None:
        """At the connection limit with nothing idle to close: read the request, answer 503."""
        try:
            if self.read_head() is not None:
                self.send(error_reply(503, f"server busy: {self.server.max_connections} connections open"), True)
                self.drain_and_close()
        except (HttpError, _Gone, OSError):
            pass


# ------------------------------------------------------------------------------------------- the server
class _Workers:
    """Daemon threads that run connections, started when none is free and reused after (starting a thread costs
    hundreds of microseconds; a client that connects per request, as ``requests.post`` does, would pay it each
    time). Daemon threads never hold the process up at exit."""

    def __init__(self) -> None:
        self.jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.idle = 0  # threads waiting for a job that no submit has claimed yet
        self.threads = 0

    def submit(self, job: Callable[[], None]) -> None:
        with self.lock:
            if self.idle:
                self.idle -= 1
            else:
                self.threads += 1
                threading.Thread(target=self._run, name="dexvla-http", daemon=True).start()
        self.jobs.put(job)

    def stop(self) -> None:
        with self.lock:
            for _ in range(self.idle):
                self.jobs.put(None)
            self.idle = 0

    def _run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception:  # pragma: no cover - a connection's own errors end in its serve()
                log.exception("connection worker failed")
            with self.lock:
                self.idle += 1


class HttpServer:
    def __init__(self, host: str, port: int, handler: Callable[[HttpRequest], HttpReply], max_connections: int = 64,
                 idle_timeout_s: float = 60.0, max_body_bytes: int = 32 * 1024 * 1024):
        self.handler = handler
        self.max_connections = max(1, max_connections)
        self.idle_timeout_s = idle_timeout_s
        self.max_body_bytes = max_body_bytes
        self.socket = socket.create_server((host, port), backlog=128)  # OSError here: the caller says why
        self.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connections: set[_Connection] = set()
        self.workers = _Workers()
        self.lock = threading.Lock()
        self.closing = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._stopped = threading.Event()
        self._stopped.set()
        self._date = (0, "")

    @property
    def port(self) -> int:
        return self.socket.getsockname()[1]

    def date(self) -> str:
        now = int(time.time())
        if self._date[0] != now:
            self._date = (now, formatdate(now, usegmt=True))
        return self._date[1]

    def respond(self, req: HttpRequest) -> HttpReply:
        try:
            reply = self.handler(req)
        except Exception as e:  # the handler's own failure: the client gets a 500, the server goes on
            log.exception("handler failed on %s %s", req.method, req.path)
            reply = error_reply(500, f"internal error: {type(e).__name__}: {e}")
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s %s %s -> %d (%d bytes in, %d out)", req.peer, req.method, req.path, reply.status,
                      len(req.body), len(reply.body))
        return reply

    # ---- connections
    def admit(self, conn: _Connection) -> bool:
        """Count a new connection in; at the limit close the longest-idle one, or else refuse this one."""
        with self.lock:
            if len(self.connections) >= self.max_connections:
                idle = [c for c in self.connections if c.idle_since is not None]
                if not idle:
                    return False
                victim = min(idle, key=lambda c: c.idle_since or 0.0)
                self.connections.discard(victim)
                victim.evict()
            self.connections.add(conn)
            return True

    def forget(self, conn: _Connection) -> None:
        with self.lock:
            self.connections.discard(conn)

    def _accept(self) -> None:
        try:
            sock, addr = self.socket.accept()
        except (BlockingIOError, InterruptedError, ConnectionAbortedError):
            return
        except OSError:  # out of file descriptors, ...: back off a little, keep serving
            log.warning("accept failed", exc_info=True)
            time.sleep(0.05)
            return
        sock.setblocking(True)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = _Connection(sock, str(addr[0]) if isinstance(addr, tuple) else str(addr), self)
        self.workers.submit(conn.serve)

    def serve_forever(self) -> None:
        self._stopped.clear()
        self.socket.setblocking(False)
        try:
            with selectors.DefaultSelector() as sel:
                sel.register(self.socket, selectors.EVENT_READ)
                sel.register(self._wake_r, selectors.EVENT_READ)
                while not self.closing:
                    for key, _ in sel.select():
                        if key.fileobj is self.socket and not self.closing:
                            self._accept()
        finally:
            self._stopped.set()

    def shutdown(self) -> None:
        """Stop accepting and close idle connections; a request in progress is answered, then its connection
        closes. Returns once the accept loop has ended."""
        self.closing = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._stopped.wait(timeout=10)
        self._close_idle()

    def server_close(self) -> None:
        self.closing = True
        for s in (self.socket, self._wake_r, self._wake_w):
            s.close()
        self._close_idle()
        self.workers.stop()

    def _close_idle(self) -> None:
        with self.lock:
            for c in self.connections:
                if c.idle_since is not None:
                    c.evict()


def _shut(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
