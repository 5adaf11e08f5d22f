"""A strict ``multipart/form-data`` parser (RFC 7578 framing, RFC 2046 delimiters) for a body already in memory.

    parts = parse_form(body, "multipart/form-data; boundary=xyz", FormLimits())

Parts come back in order, their content as views into ``body`` (nothing is copied). A framing fault (no or a
bad boundary, a body without the boundary, a part whose headers or content are cut off, no closing delimiter,
a part without ``Content-Disposition: form-data; name=...``) or a limit passed (part count, header size) raises
:class:`FormError`: an HTTP status (4xx) and a message that says which part is at fault. Quoted parameter
values are taken as browsers and urllib3 write them (``"`` is sent percent-encoded, backslashes are literal).
"""

from __future__ import annotations

import re
import urllib.parse
from dataclasses import dataclass

MAX_BOUNDARY = 70  # RFC 2046, 5.1.1
_BOUNDARY = re.compile(r"[0-9A-Za-z'()+_,\-./:=? ]{0,69}[0-9A-Za-z'()+_,\-./:=?]")
_PARAM = re.compile(r'\s*([^\s=;"]+)\s*=\s*("[^"]*"|[^;"]*?)\s*(?:;|$)')


class FormError(Exception):
    """A malformed or oversized form: ``status`` (4xx) and a message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass
class FormLimits:
    max_parts: int = 64
    max_part_head_bytes: int = 8192


@dataclass
class Part:
    name: str
    filename: str | None  # None: a plain field
    content_type: str  # "" when the part has none
    data: memoryview

    def text(self, where: str) -> str:
        try:
            return str(self.data, "utf-8")
        except UnicodeDecodeError:
            raise FormError(400, f"{where}: not UTF-8 text") from None


# ------------------------------------------------------------------------------------------- headers
def header_params(params: str, where: str) -> dict[str, str]:
    """``a=1; b="x y"`` -> ``{"a": "1", "b": "x y"}`` (names lower-cased; the first of a repeated name wins)."""
    out: dict[str, str] = {}
    pos, params = 0, params.strip()
    while pos < len(params):
        m = _PARAM.match(params, pos)
        if m is None:
            raise FormError(400, f"{where}: malformed parameters {params[pos:pos + 60]!r}")
        value = m.group(2)
        out.setdefault(m.group(1).lower(), value[1:-1] if value.startswith('"') else value)
        pos = m.end()
    return out


def boundary_of(content_type: str) -> bytes:
    """The boundary of a ``multipart/form-data; boundary=...`` Content-Type."""
    kind, _, params = content_type.partition(";")
    if kind.strip().lower() != "multipart/form-data":
        raise FormError(415, f"multipart/form-data expected, not {kind.strip() or 'nothing'}")
    value = header_params(params, "Content-Type").get("boundary")
    if value is None:
        raise FormError(400, "Content-Type multipart/form-data lacks its boundary parameter")
    if not _BOUNDARY.fullmatch(value):
        raise FormError(400, f"multipart boundary {value[:80]!r} is not valid (1-{MAX_BOUNDARY} letters, digits or "
                             "'()+_,-./:=? , not ending in a space)")
    return value.encode("ascii")


def _disposition(value: bytes, where: str) -> tuple[str, str | None]:
    """A part's ``Content-Disposition`` -> its field name and filename."""
    try:
        text = value.decode("utf-8")
    except UnicodeDecodeError:
        raise FormError(400, f"{where}: Content-Disposition is not UTF-8") from None
    kind, _, params = text.partition(";")
    if kind.strip().lower() != "form-data":
        raise FormError(400, f"{where}: Content-Disposition {kind.strip()[:40]!r}, form-data expected")
    p = header_params(params, f"{where}: Content-Disposition")
    if "name" not in p:
        raise FormError(400, f"{where}: Content-Disposition has no name")
    filename = p.get("filename")
    if "filename*" in p:  # RFC 5987: charset'language'percent-encoded
        filename = urllib.parse.unquote(p["filename*"].split("'", 2)[-1])
    return p["name"], filename


def _part_head(head: bytes, where: str) -> tuple[str, str | None, str]:
    disposition, content_type = None, ""
    for line in head.split(b"\r\n") if head else []:
        key, sep, value = line.partition(b":")
        if not sep or not key.strip():
            raise FormError(400, f"{where}: malformed header line {line[:60]!r}")
        key = key.strip().lower()
        if key == b"content-disposition":
            if disposition is not None:
                raise FormError(400, f"{where}: two Content-Disposition headers")
            disposition = value
        elif key == b"content-type":
            content_type = value.decode("latin-1").strip()
    if disposition is None:
        raise FormError(400, f"{where}: no Content-Disposition header")
    name, filename = _disposition(disposition, where)
    return name, filename, content_type


# ------------------------------------------------------------------------------------------- framing
def parse_form(body: bytes | bytearray, content_type: str, limits: FormLimits) -> list[Part]:
    """All parts of a form body, in order."""
    boundary = boundary_of(content_type)
    delimiter = b"\r\n--" + boundary
    pos = _first_delimiter(body, boundary)
    view = memoryview(body)
    parts: list[Part] = []
    while True:
        where = f"multipart part {len(parts)}"
        if body.startswith(b"--", pos):
            return parts  # the closing delimiter; an epilogue after it is ignored
        if len(parts) >= limits.max_parts:
            raise FormError(413, f"more than {limits.max_parts} parts in the form")
        start = _line_end(body, pos, where)
        head, content = _split_head(body, start, where, limits.max_part_head_bytes)
        name, filename, ctype = _part_head(head, where)
        end = body.find(delimiter, content)
        if end < 0:
            raise FormError(400, f"{where} ({name!r}): not closed by the boundary (truncated body?)")
        parts.append(Part(name, filename, ctype, view[content:end]))
        pos = end + len(delimiter)


def _first_delimiter(body: bytes | bytearray, boundary: bytes) -> int:
    """Just past the first ``--boundary`` (a preamble before it is skipped)."""
    dash = b"--" + boundary
    if body.startswith(dash):
        return len(dash)
    found = body.find(b"\r\n" + dash)
    if found < 0:
        raise FormError(400, "multipart body does not contain its boundary (empty or truncated body, or not the "
                             "boundary of the Content-Type)")
    return found + 2 + len(dash)


def _line_end(body: bytes | bytearray, pos: int, where: str) -> int:
    """After a delimiter: skip transport padding (spaces, tabs) and the CRLF; where the part's headers start."""
    while body.startswith((b" ", b"\t"), pos):
        pos += 1
    if not body.startswith(b"\r\n", pos):
        what = "the body ends" if pos >= len(body) else f"{bytes(body[pos:pos + 20])!r} follows"
        raise FormError(400, f"{where}: malformed delimiter ({what} where a line end or '--' belongs)")
    return pos + 2


def _split_head(body: bytes | bytearray, start: int, where: str, max_head: int) -> tuple[bytes, int]:
    """A part's header block and where its content starts."""
    if body.startswith(b"\r\n", start):
        return b"", start + 2
    end = body.find(b"\r\n\r\n", start, start + max_head + 4)
    if end < 0:
        if len(body) - start > max_head:
            raise FormError(431, f"{where}: headers exceed {max_head} bytes")
        raise FormError(400, f"{where}: headers not ended by a blank line (truncated body?)")
    return bytes(body[start:end]), end + 4
