"""Bytes of one client connection -> request events, by ``httptools`` (the llhttp parser): request line and headers,
Content-Length and chunked framing, pipelined requests, a head bounded in size.

    parser = RequestParser()
    parser.feed(data)                  # b"" at the client's end of stream
    while parser.events: event = parser.events.popleft()   # RequestHead, then bytes (body pieces), then END

Everything malformed raises :class:`ParseError` with the status to answer and a one-line message.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import httptools

MAX_HEAD_BYTES = 64 * 1024  # request line + headers


@dataclass(frozen=True)
class RequestHead:
    method: str
    target: str  # as sent (path and query, percent-escaped)
    version: str  # "1.0", "1.1"
    headers: tuple[tuple[str, str], ...]  # (lower-case name, value) in the order sent; repeats kept
    keep_alive: bool  # what the request asks for: HTTP/1.1 unless "Connection: close", HTTP/1.0 with "keep-alive"


END = object()  # the end of a request's body


class ParseError(Exception):
    """A request that cannot be parsed: ``status`` to answer it with, ``message`` naming what is wrong."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


class RequestParser:
    """One connection's parser; :meth:`feed` appends what it completes to :attr:`events`."""

    def __init__(self, max_head_bytes: int = MAX_HEAD_BYTES):
        self.max_head_bytes = max_head_bytes
        self.events: deque[RequestHead | bytes | object] = deque()
        self.in_message = False  # between a request's first byte and its end
        self.in_body = False
        self.chunked = False
        self._parser = httptools.HttpRequestParser(self)
        self._target = bytearray()
        self._headers: list[tuple[str, str]] = []
        self._head_seen = 0  # bytes of the current head's target and complete headers
        self._head_pending = 0  # bytes fed after the feed the current head began in, while it is not complete
        self._began = False  # a request began in the current feed

    @property
    def idle(self) -> bool:
        """No request begun and none waiting."""
        return not self.in_message and not self.events

    def feed(self, data: bytes) -> None:
        if not data:  # the client ended its side
            if self.in_message:
                where = "body" if self.in_body else "head"
                raise ParseError(400, f"malformed request: the client ended its side in the middle of the {where}")
            return
        self._began = False
        try:
            self._parser.feed_data(data)
        except httptools.HttpParserUpgrade:
            raise ParseError(400, "malformed request: protocol upgrades are not served") from None
        except httptools.HttpParserError as e:
            if isinstance(e.__cause__ or e.__context__, ParseError):  # raised by a callback of ours
                raise (e.__cause__ or e.__context__) from None
            raise self._error(str(e)) from None
        if self.in_message and not self.in_body and not self._began:  # all of this feed is the head's
            self._head_pending += len(data)  # (what the parser holds of a header not yet complete, too)
            if self._head_pending > self.max_head_bytes:
                raise ParseError(431, f"request head exceeds the limit of {self.max_head_bytes} bytes")

    def _error(self, what: str) -> ParseError:
        if "Transfer-Encoding" in what and "invalid" in what:
            return ParseError(501, "malformed request: only Transfer-Encoding: chunked is served")
        if self.in_body and self.chunked:
            return ParseError(400, f"malformed chunked body ({what})")
        return ParseError(400, f"malformed request: {what}")

    # ---- httptools callbacks
    def on_message_begin(self) -> None:
        self.in_message, self.in_body, self.chunked = True, False, False
        self._target.clear()
        self._headers = []
        self._head_seen = self._head_pending = 0
        self._began = True

    def on_url(self, url: bytes) -> None:
        self._target += url
        self._count(len(url))

    def on_header(self, name: bytes, value: bytes) -> None:
        self._headers.append((name.decode("latin-1").lower(), value.decode("latin-1")))
        self._count(len(name) + len(value) + 4)

    def _count(self, n: int) -> None:
        self._head_seen += n
        if self._head_seen > self.max_head_bytes:
            raise ParseError(431, f"request head exceeds the limit of {self.max_head_bytes} bytes")

    def on_headers_complete(self) -> None:
        p = self._parser
        self.in_body = True
        self.chunked = any(k == "transfer-encoding" and "chunked" in v.lower() for k, v in self._headers)
        self.events.append(RequestHead(p.get_method().decode("latin-1"), self._target.decode("latin-1"),
                                       p.get_http_version(), tuple(self._headers), bool(p.should_keep_alive())))

    def on_body(self, body: bytes) -> None:
        self.events.append(bytes(body))

    def on_message_complete(self) -> None:
        self.in_message = self.in_body = False
        self.events.append(END)
