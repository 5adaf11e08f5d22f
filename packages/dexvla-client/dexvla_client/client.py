"""One policy server over HTTP: :class:`PolicyClient` (one keep-alive connection; one request, one chunk) and
:class:`ServerError` (the server answered with an error).

    client = PolicyClient("http://127.0.0.1:8000")
    info = client.info()                              # GET /v1/info: a PolicyInfo
    chunk, timings = client.act(Observation(images, state, "pick up the cube"))   # POST /v1/act
    actions = client.process_frame([front, wrist], "pick up the cube", state)     # POST /process_frame
"""

from __future__ import annotations

import base64
import http.client
import json
import socket
import urllib.parse
import uuid
from typing import Any

import msgpack
import numpy as np

from .types import ActionChunk, Observation, PolicyInfo
from .wire import JSON, MSGPACK, MSGPACK_TYPES, check_actions, encode_png, multipart, raw_image


class ServerError(Exception):
    """The server answered with an error status (``status``) and message."""

    def __init__(self, status: int, message: str):
        super().__init__(f"HTTP {status}: {message}")
        self.status = status
        self.message = message


class PolicyClient:
    """One keep-alive HTTP connection to a policy server (reconnects once when the server closed it)."""

    def __init__(self, url: str, token: str = "", timeout: float = 30.0, session: str | None = None,
                 fmt: str = "msgpack"):
        parsed = urllib.parse.urlparse(url if "://" in url else f"http://{url}")
        if parsed.scheme != "http" or not parsed.hostname:
            raise ValueError(f"policy server URL {url!r}: http://HOST:PORT expected")
        if fmt not in ("msgpack", "json"):
            raise ValueError(f"fmt must be 'msgpack' or 'json', got {fmt!r}")
        self.url = url
        self.host, self.port = parsed.hostname, parsed.port or 80
        self.token = token
        self.timeout = timeout
        self.session = session or uuid.uuid4().hex
        self.fmt = fmt
        self.conn: http.client.HTTPConnection | None = None
        self._info: PolicyInfo | None = None

    # ---- transport
    def _connect(self) -> http.client.HTTPConnection:
        if self.conn is None:
            self.conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
            self.conn.connect()
            self.conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self.conn

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def request(self, method: str, path: str, body: bytes | None = None,
                content_type: str = JSON) -> tuple[int, str, bytes]:
        headers = {"X-Session-Id": self.session}
        if body is not None:
            headers["Content-Type"] = content_type
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        for attempt in (0, 1):
            try:
                conn = self._connect()
                conn.request(method, path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
                if resp.getheader("Connection", "").lower() == "close":
                    self.close()
                return resp.status, resp.getheader("Content-Type", ""), data
            except (ConnectionResetError, BrokenPipeError, http.client.RemoteDisconnected,
                    http.client.CannotSendRequest, http.client.ResponseNotReady):
                self.close()  # a keep-alive connection the server dropped: one fresh try
                if attempt:
                    raise
            except BaseException:
                self.close()
                raise
        raise AssertionError("unreachable")

    def _decoded(self, status: int, ctype: str, data: bytes) -> dict[str, Any]:
        try:
            if ctype.startswith(MSGPACK_TYPES):
                obj = msgpack.unpackb(data, raw=False)
            else:
                obj = json.loads(data)
        except (ValueError, RecursionError):  # malformed, truncated, not UTF-8, or nested too deep
            raise ServerError(status, f"unreadable answer ({len(data)} bytes, {ctype or 'no content type'})") from None
        if status >= 400:
            raise ServerError(status, obj.get("error", str(obj)) if isinstance(obj, dict) else str(obj))
        if not isinstance(obj, dict):
            raise ServerError(status, "answer is not an object")
        return obj

    # ---- API
    def health(self) -> bool:
        try:
            status, _, _ = self.request("GET", "/healthz")
        except OSError:
            return False
        return status == 200

    def info(self, refresh: bool = False) -> PolicyInfo:
        if self._info is None or refresh:
            obj = self._decoded(*self.request("GET", "/v1/info"))
            known = set(PolicyInfo.__dataclass_fields__)
            try:
                self._info = PolicyInfo(**{k: v for k, v in obj.items() if k in known})
            except (TypeError, ValueError) as e:
                raise ServerError(200, f"/v1/info answer is not a policy description: {e}") from None
        return self._info

    def act(self, obs: Observation, reset: bool = False) -> tuple[ActionChunk, dict[str, float]]:
        """One chunk for ``obs``, checked (shape, finite); raises :class:`ServerError` or ``ValueError``."""
        images = {k: raw_image(v) for k, v in obs.images.items()}
        body: dict[str, Any] = {"prompt": obs.prompt, "state": np.asarray(obs.state, np.float32).tolist(),
                                "images": images, "reset": bool(reset), "session": self.session}
        if obs.step is not None:
            body["step"] = int(obs.step)
        if obs.prefix is not None:
            body["prefix"] = np.asarray(obs.prefix, np.float32).tolist()
            body["delay"] = int(obs.delay)
        if self.fmt == "msgpack":
            payload, ctype = msgpack.packb(body, use_bin_type=True), MSGPACK
        else:
            for im in images.values():
                im["data"] = base64.b64encode(im["data"]).decode()
            payload, ctype = json.dumps(body).encode(), JSON
        obj = self._decoded(*self.request("POST", "/v1/act", payload, ctype))
        info = self.info()
        actions = check_actions(obj.get("actions"), action_dim=info.action_dim)
        meaning = obj.get("meaning", info.meaning)
        chunk = ActionChunk(actions, meaning, list(obj.get("gripper_dims", info.gripper_dims)))
        return chunk, dict(obj.get("timings") or {})

    def process_frame(self, images: list[np.ndarray], text: str, states: np.ndarray | None = None,
                      first: bool = False, encoded: list[bytes] | None = None) -> np.ndarray:
        """Dexbotic's request: PNG images in camera order (or ``encoded`` PNG/JPEG bytes) -> ``response`` as
        float32 [T, D]."""
        boundary = uuid.uuid4().hex
        parts = [("text", None, text.encode()), ("episode_first_frame", None, b"True" if first else b"False")]
        if states is not None:
            parts.append(("states", None, json.dumps(np.asarray(states, np.float32).tolist()).encode()))
        files = encoded if encoded is not None else [encode_png(im) for im in images]
        parts += [("image", f"image_{i}.png", data) for i, data in enumerate(files)]
        body = multipart(parts, boundary)
        obj = self._decoded(*self.request("POST", "/process_frame", body, f"multipart/form-data; boundary={boundary}"))
        return check_actions(obj.get("response"))
