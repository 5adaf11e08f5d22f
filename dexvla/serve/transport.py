"""The service's HTTP/1.1 transport: one asyncio event loop receives every request whole, a bounded pool of request
threads runs the application on it, and the loop writes the answer.

    http = HttpServer(handler, TransportConfig(port=8000))   # binds now (OSError when the address is taken)
    threading.Thread(target=http.serve).start(); ...; http.stop()

Stages of one request, data flowing one way:

1. **receive** (event loop, no thread held): bytes are parsed by :mod:`~dexvla.serve.http_parse` (``httptools``:
   request line, headers, Content-Length or chunked framing, pipelining); ``Expect: 100-continue`` is answered
   here. The whole request, head and body, must arrive within ``request_timeout_s`` of its first byte (a
   deadline, not an idle timeout: a client sending one byte a second is answered 408 and closed), so slow or
   stalled senders hold a coroutine and a socket, never a request thread, and cannot starve the others. Between
   requests a keep-alive connection may idle ``idle_timeout_s``.
2. **admit** (event loop): :meth:`Handler.admit` judges the head alone (authentication first, then route,
   method, declared size) before a byte of the body is read; a refusal is answered at once (no ``100
   Continue``), and the unread rest of a refused body is read and dropped afterwards (at most ``DRAIN_BYTES``
   for ``DRAIN_S``) so that a client still sending gets the answer, not a reset connection.
3. **handle** (a request thread, ``threads`` of them): :meth:`Handler.handle` turns the request into a
   :class:`Reply`.
4. **send** (event loop): the answer's head and body in one write (``TCP_NODELAY`` is on), under the same
   deadline for a client that does not read.

Every refusal of the transport itself (malformed HTTP, head over ``MAX_HEAD_BYTES``, unsupported version or
transfer coding, a deadline passed) is a JSON ``{"error": message}`` with its 4xx/5xx status, as the
application's are, and closes the connection. Past ``max_connections`` open connections an answer closes its
connection. Nothing a client sends stops the server.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import struct
import threading
import urllib.parse
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import NamedTuple, Protocol

from .http_parse import END, MAX_HEAD_BYTES, ParseError, RequestHead, RequestParser

log = logging.getLogger("dexvla.serve")

JSON = "application/json"
READ_BYTES = 256 * 1024  # one read from a connection: a 224x224 PNG form arrives in one
DRAIN_BYTES = 256 * 1024 * 1024  # how much of a refused body is read (and dropped) after its answer
DRAIN_S = 5.0
SHUTDOWN_S = 5.0  # how long stop() waits for the requests in progress
REASONS = {s.value: s.phrase.encode() for s in HTTPStatus}


class Reply(NamedTuple):
    """An answer: status, body and its content type."""

    status: int
    body: bytes
    content_type: str = JSON


def error_reply(status: int, message: str) -> Reply:
    """The one form of every error answer: ``{"error": message}``."""
    return Reply(status, json.dumps({"error": message}).encode(), JSON)


@dataclass(frozen=True)
class Head:
    """A request's line and headers, as the application sees them."""

    method: str
    path: str  # percent-decoded, without the query
    version: str  # "1.0" or "1.1"
    headers: tuple[tuple[str, str], ...]  # (lower-case name, value), in the order sent; repeats kept
    peer: str  # the client's address
    keep_alive: bool = True  # whether the client asks to keep the connection open

    def header(self, name: str) -> str:
        """The first value of header ``name`` (lower-case), or ""."""
        for key, value in self.headers:
            if key == name:
                return value
        return ""

    def count(self, name: str) -> int:
        return sum(key == name for key, _ in self.headers)

    @property
    def content_type(self) -> str:
        return self.header("content-type")

    @property
    def mimetype(self) -> str:
        return self.content_type.split(";", 1)[0].strip().lower()

    @property
    def chunked(self) -> bool:
        return "chunked" in self.header("transfer-encoding").lower()


@dataclass(frozen=True)
class Request:
    head: Head
    body: bytes


class Handler(Protocol):
    """What the transport serves."""

    def admit(self, head: Head) -> Reply | None:
        """A refusal judged from the head alone (run on the event loop: must be quick), or None to read the body."""

    def handle(self, request: Request) -> Reply:
        """The answer to a whole request (run on a request thread). Must not raise."""


@dataclass
class TransportConfig:
    """How the transport serves; :class:`~dexvla.serve.server.ServeConfig` carries these fields."""

    host: str = "127.0.0.1"
    port: int = 0
    threads: int = 16  # request threads: requests handled at once
    max_connections: int = 256  # open connections kept alive; past it an answer closes its connection
    idle_timeout_s: float = 60.0  # a keep-alive connection that starts no request this long is closed
    request_timeout_s: float = 30.0  # a request's head and body must arrive within this of its first byte
    max_body_bytes: int = 32 * 1024 * 1024  # a chunked body is cut off (413) past this


class _Refused(Exception):
    """A request answered without running the application; ``drain``: its unread body is read after."""

    def __init__(self, reply: Reply, drain: bool = False):
        self.reply = reply
        self.drain = drain


class _Gone(Exception):
    """The client closed its side."""


class _Connection:
    """One client connection: its parser and whether a request is in progress."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader = reader
        self.writer = writer
        peer = writer.get_extra_info("peername")
        self.peer = str(peer[0]) if peer else ""
        self.parser = RequestParser(MAX_HEAD_BYTES)
        self.pending = b""  # bytes read while idle, parsed with the request they begin (under its deadline)
        self.busy = False  # between a request's first byte and its answer written
        self.task: asyncio.Task | None = None

    async def read(self) -> None:
        """Feed the next bytes the client sends to the parser; at the client's end of stream ``_Gone`` between
        requests, a ``ParseError`` (answered 400) in the middle of one: a client that half-closes after a request
        cut short still reads why."""
        data = await self.reader.read(READ_BYTES)
        if not data and self.parser.idle:
            raise _Gone
        self.parser.feed(data)

    async def wait_for_request(self) -> None:
        """The first bytes of the next request (``_Gone`` if the client ends the connection instead)."""
        self.pending = await self.reader.read(READ_BYTES)
        if not self.pending:
            raise _Gone

    async def next_event(self) -> RequestHead | bytes | object:
        if self.pending:
            data, self.pending = self.pending, b""
            self.parser.feed(data)
        while not self.parser.events:
            await self.read()
        return self.parser.events.popleft()


class HttpServer:
    """The transport (see the module's docstring); the socket is bound at construction."""

    def __init__(self, handler: Handler, config: TransportConfig):
        self.handler = handler
        self.config = config
        self.sock = socket.create_server((config.host, config.port), backlog=128)
        self.sock.setblocking(False)
        self.pool = ThreadPoolExecutor(max_workers=max(1, config.threads), thread_name_prefix="dexvla-request")
        self.loop = asyncio.new_event_loop()
        self.connections: set[_Connection] = set()
        self._stop_requested = threading.Event()
        self._wake: asyncio.Event | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._serving = False

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    # ------------------------------------------------------------------------------------------ life
    def serve(self) -> None:
        """Serve until :meth:`stop` (from another thread); answers the requests in progress before it returns."""
        with self._lock:
            if self._stop_requested.is_set() or self.loop.is_closed():
                return
            self._serving = True
        try:
            self.loop.run_until_complete(self._serve())
        finally:
            self._close()

    def stop(self) -> None:
        """Stop accepting, answer the requests in progress (at most ``SHUTDOWN_S``), close every connection.
        Thread-safe; returns once the server has stopped."""
        with self._lock:
            self._stop_requested.set()
            serving = self._serving
        if serving:
            if self.loop.is_running() and self._wake is not None:
                self.loop.call_soon_threadsafe(self._wake.set)
            self._done.wait(SHUTDOWN_S + 5.0)
        else:
            self._close()

    def _close(self) -> None:
        with self._lock:
            if self.loop.is_closed():
                return
            if not self.loop.is_running():
                # interrupted (Ctrl-C) or never started: finish what is open, then close
                self.loop.run_until_complete(self._shutdown())
                self.loop.close()
            self.sock.close()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self._done.set()

    async def _serve(self) -> None:
        self._wake = asyncio.Event()
        if self._stop_requested.is_set():
            return
        self.listener = await asyncio.start_server(self._connection, sock=self.sock, limit=READ_BYTES)
        await self._wake.wait()
        await self._shutdown()

    async def _shutdown(self) -> None:
        listener = getattr(self, "listener", None)
        if listener is not None:
            listener.close()
        for c in list(self.connections):
            if not c.busy and c.task is not None:
                c.task.cancel()
        busy = [c.task for c in self.connections if c.busy and c.task is not None]
        if busy:
            await asyncio.wait(busy, timeout=SHUTDOWN_S)
        rest = [c.task for c in self.connections if c.task is not None and not c.task.done()]
        for t in rest:
            t.cancel()
        if rest:
            await asyncio.wait(rest, timeout=1.0)

    # ------------------------------------------------------------------------------------------ connections
    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = _Connection(reader, writer)
        conn.task = asyncio.current_task()
        self.connections.add(conn)
        try:
            while not self._stop_requested.is_set() and await self._exchange(conn):
                pass
        except (_Gone, ConnectionError, OSError, asyncio.CancelledError):
            pass
        except Exception:  # a bug of the transport's: log it, close this connection, serve on
            log.exception("connection from %s failed", conn.peer)
        finally:
            self.connections.discard(conn)
            writer.close()

    async def _exchange(self, conn: _Connection) -> bool:
        """One request and its answer; whether the connection stays open for another."""
        cfg = self.config
        if conn.parser.idle:
            try:  # idle: wait for the next request's first byte
                async with asyncio.timeout(cfg.idle_timeout_s):
                    await conn.wait_for_request()
            except TimeoutError:
                return False
        conn.busy = True
        try:
            reply, keep = await self._answer(conn)
        finally:
            conn.busy = False
        return keep and reply is not None

    async def _answer(self, conn: _Connection) -> tuple[Reply | None, bool]:
        cfg = self.config
        deadline = self.loop.time() + cfg.request_timeout_s
        try:
            async with asyncio.timeout_at(deadline):
                request = await self._receive(conn)
        except _Refused as r:
            await self._send(conn, r.reply, close=True, deadline=deadline + DRAIN_S)
            if r.drain:
                await _drain(conn.reader)
            return r.reply, False
        except TimeoutError:
            reply = error_reply(408, f"the request did not arrive whole within {cfg.request_timeout_s:g} s")
            await self._send(conn, reply, close=True, deadline=self.loop.time() + 1.0)
            return reply, False
        except ParseError as e:
            reply = error_reply(e.status, e.message)
            await self._send(conn, reply, close=True, deadline=self.loop.time() + 1.0)
            return reply, False
        try:
            reply = await self.loop.run_in_executor(self.pool, self.handler.handle, request)
        except RuntimeError:  # the pool was shut down: the server is stopping
            reply = error_reply(503, "the server is shutting down")
        keep = request.head.keep_alive and len(self.connections) <= cfg.max_connections \
            and not self._stop_requested.is_set()
        await self._send(conn, reply, close=not keep, deadline=self.loop.time() + cfg.request_timeout_s,
                         http10=request.head.version == "1.0")
        return reply, keep

    async def _receive(self, conn: _Connection) -> Request:
        """The whole next request (raises ``_Refused`` with the answer for one that is refused)."""
        event = await conn.next_event()
        assert isinstance(event, RequestHead), event
        head = _head(event, conn.peer)
        refusal = self._check_head(head) or self.handler.admit(head)
        expects = head.version == "1.1" and head.header("expect").lower() == "100-continue"
        if refusal is not None:  # a client waiting for 100 Continue sends no body: none to drain
            raise _Refused(refusal, drain=bool(head.header("content-length") or head.chunked) and not expects)
        if expects and conn.parser.in_message:
            conn.writer.write(b"HTTP/1.1 100 Continue\r\n\r\n")
        chunks, size = [], 0
        while (event := await conn.next_event()) is not END:
            size += len(event)
            if size > self.config.max_body_bytes:
                raise _Refused(error_reply(413, f"request body exceeds the limit of {self.config.max_body_bytes} "
                                                "bytes"), drain=True)
            chunks.append(event)
        return Request(head, chunks[0] if len(chunks) == 1 else b"".join(chunks))

    @staticmethod
    def _check_head(head: Head) -> Reply | None:
        """What no route may see: a request line without an HTTP version, a version other than HTTP/1.x, an
        HTTP/1.1 request without its Host header."""
        if head.version == "0.9":
            return error_reply(400, "malformed request: no HTTP version in the request line")
        if head.version not in ("1.0", "1.1"):
            return error_reply(505, f"HTTP/{head.version} is not served; use HTTP/1.1")
        if head.version == "1.1" and not head.count("host"):
            return error_reply(400, "malformed request: an HTTP/1.1 request needs a Host header")
        return None

    async def _send(self, conn: _Connection, reply: Reply, close: bool, deadline: float,
                    http10: bool = False) -> None:
        """The answer in one write; ``close`` says so to the client (an HTTP/1.0 client kept alive is told that)."""
        connection = b"Connection: close\r\n" if close else b"Connection: keep-alive\r\n" if http10 else b""
        conn.writer.write(b"HTTP/1.1 %d %s\r\nContent-Type: %s\r\nContent-Length: %d\r\n%s\r\n%s" % (
            reply.status, REASONS.get(reply.status, b""), reply.content_type.encode("latin-1"), len(reply.body),
            connection, reply.body))
        if not conn.writer.transport.get_write_buffer_size():  # all of it went out at once: nothing to wait for
            return
        try:
            async with asyncio.timeout_at(deadline):
                await conn.writer.drain()
        except TimeoutError:  # a client that does not read its answer: reset, so no unsent data lingers
            sock = conn.writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.writer.transport.abort()
            raise _Gone from None


def _head(event: RequestHead, peer: str) -> Head:
    path = urllib.parse.unquote(event.target.split("?", 1)[0]) or "/"
    return Head(event.method, path, event.version, event.headers, peer, event.keep_alive)


async def _drain(reader: asyncio.StreamReader) -> None:
    """Read and drop what the client still sends of a refused body: at most ``DRAIN_BYTES`` for ``DRAIN_S``."""
    left = DRAIN_BYTES
    try:
        async with asyncio.timeout(DRAIN_S):
            while left > 0 and (data := await reader.read(min(left, READ_BYTES))):
                left -= len(data)
    except (TimeoutError, ConnectionError, OSError):
        pass
