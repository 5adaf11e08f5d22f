"""Talking to a policy server: :class:`PolicyClient` (one request, one chunk) and :class:`DexClient` (one
action per control step, from chunks, by one of four execution schemes).

    client = DexClient("http://127.0.0.1:8000", scheme="temporal")
    client.reset()
    action = client.act(obs)          # obs: Observation or {"images", "state", "prompt"}

Schemes (``t`` counts ``act`` calls since ``reset``; chunks are first made absolute with the meaning the
server reports: ``relative`` chunks add the state at request time, ``delta`` chunks add its running sum;
gripper dims are always absolute):

- ``sync``: request a chunk, execute its first ``replan`` actions (default: all), request again.
- ``temporal`` (ACT's temporal ensembling): request every step; the action for step ``t`` is the mean of
  every live chunk's prediction for ``t``, weighted ``exp(-decay * i)`` with ``i = 0`` the oldest.
- ``adaptive`` (CogACT's adaptive ensembling): request every step; predictions for ``t`` are weighted
  ``exp(alpha * cos(p_newest, p_i))``, so predictions that agree with the newest count most.
- ``rtc`` (asynchronous execution with real-time chunking): after ``execute`` actions of a chunk the next
  request leaves on a background thread while the robot goes on; the new chunk takes over ``delay`` steps
  later. Its first ``delay`` actions are the ones executed meanwhile (frozen), and the following ones blend
  from the old chunk into the new with exponentially decaying weights over the overlap (RTC's soft mask,
  applied to the returned chunk). ``act`` never waits unless the answer is later than ``delay`` steps.
"""

from __future__ import annotations

import base64
import http.client
import json
import socket
import threading
import urllib.parse
import uuid
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from ..data.transforms import from_delta
from ..policies.types import ActionChunk, Observation, PolicyInfo
from .protocol import JSON, MSGPACK, check_actions, encode_image, raw_image

SCHEMES = ("sync", "temporal", "adaptive", "rtc")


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
            if ctype.startswith("application/msgpack") or ctype.startswith("application/x-msgpack"):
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
        files = encoded if encoded is not None else [encode_image(im) for im in images]
        parts += [("image", f"image_{i}.png", data) for i, data in enumerate(files)]
        body = multipart(parts, boundary)
        obj = self._decoded(*self.request("POST", "/process_frame", body, f"multipart/form-data; boundary={boundary}"))
        return check_actions(obj.get("response"))


def multipart(parts: list[tuple[str, str | None, bytes]], boundary: str) -> bytes:
    """A multipart/form-data body of (name, filename or None, bytes) parts."""
    out = []
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        head = f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
        if filename:
            head += "Content-Type: image/png\r\n"
        out += [head.encode(), b"\r\n", data, b"\r\n"]
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out)


def absolute(chunk: ActionChunk, state: np.ndarray) -> np.ndarray:
    """A chunk in absolute terms, integrated with the meaning it came with; ``command`` actions (a space of their
    own) are executed as they are, like absolute targets."""
    if chunk.meaning in ("absolute", "command"):
        return np.asarray(chunk.actions, dtype=np.float32)
    return np.asarray(from_delta(chunk.actions, np.asarray(state, np.float32).reshape(-1), chunk.meaning,
                                 chunk.gripper_dims), dtype=np.float32)


@dataclass
class _Plan:
    start: int  # the step its action 0 is for
    actions: np.ndarray  # absolute [T, D]


class DexClient:
    def __init__(self, server: str | PolicyClient, scheme: str = "sync", replan: int | None = None,
                 decay: float = 0.01, alpha: float = 0.1, execute: int | None = None, delay: int = 1,
                 token: str = "", timeout: float = 30.0):
        if scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
        self.client = server if isinstance(server, PolicyClient) else PolicyClient(server, token, timeout)
        self.info = self.client.info()
        T = self.info.horizon
        self.scheme = scheme
        self.replan = replan or T
        self.decay, self.alpha = decay, alpha
        self.delay = delay
        self.execute = execute if execute is not None else max(1, (T - delay) // 2)
        if not 0 < self.replan <= T:
            raise ValueError(f"replan must be in 1..{T} (the chunk length), got {self.replan}")
        if scheme == "rtc" and not (delay >= 0 and self.execute >= 1 and self.execute + delay <= T):
            raise ValueError(f"rtc needs execute >= 1 and execute + delay <= {T} (the chunk length); "
                             f"got execute={self.execute}, delay={delay}")
        self.timings: list[dict[str, float]] = []
        self.reset()

    def reset(self) -> None:
        """A new episode: the next request tells the server so (MemoryVLA clears its memory)."""
        self.t = 0
        self.first = True
        self.plans: deque[_Plan] = deque()
        self.pending: Future | None = None
        self.pending_start = 0

    def close(self) -> None:
        self.client.close()

    def _request(self, obs: Observation) -> np.ndarray:
        chunk, timings = self.client.act(obs, reset=self.first)
        self.first = False
        self.timings.append(timings)
        return absolute(chunk, obs.state)

    def act(self, observation: Observation | dict[str, Any], prompt: str | None = None) -> np.ndarray:
        """The action for this control step (absolute, in the dataset's action space)."""
        obs = _observation(observation, prompt, self.t)
        action = getattr(self, f"_{self.scheme}")(obs)
        self.t += 1
        return action

    # ---- schemes
    def _sync(self, obs: Observation) -> np.ndarray:
        if not self.plans or self.t - self.plans[0].start >= self.replan:
            self.plans = deque([_Plan(self.t, self._request(obs))])
        p = self.plans[0]
        return p.actions[self.t - p.start]

    def _live(self, obs: Observation) -> list[np.ndarray]:
        """Request a chunk for this step, drop expired ones, and return every live prediction for step t
        (oldest first)."""
        self.plans.append(_Plan(self.t, self._request(obs)))
        while self.t - self.plans[0].start >= len(self.plans[0].actions):
            self.plans.popleft()
        return [p.actions[self.t - p.start] for p in self.plans]

    def _temporal(self, obs: Observation) -> np.ndarray:
        preds = np.stack(self._live(obs))
        w = np.exp(-self.decay * np.arange(len(preds)))
        return ((w[:, None] * preds).sum(0) / w.sum()).astype(np.float32)

    def _adaptive(self, obs: Observation) -> np.ndarray:
        preds = np.stack(self._live(obs)).astype(np.float64)
        ref = preds[-1]
        cos = preds @ ref / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-12)
        w = np.exp(self.alpha * cos)
        return ((w[:, None] * preds).sum(0) / w.sum()).astype(np.float32)

    def _rtc(self, obs: Observation) -> np.ndarray:
        if not self.plans:
            self.plans.append(_Plan(self.t, self._request(obs)))
        if self.pending is not None and self.t - self.pending_start == self.delay:
            new = self.pending.result()  # waits only if the server is slower than `delay` steps
            self.pending = None
            self.plans[0] = _Plan(self.pending_start, self._blend(self.plans[0], new, self.pending_start))
        p = self.plans[0]
        i = self.t - p.start
        if self.pending is None and i >= self.execute:
            self.pending, self.pending_start = self._in_background(obs), self.t
            if self.delay == 0:
                return self._rtc_now(obs)
        return p.actions[i]

    def _rtc_now(self, obs: Observation) -> np.ndarray:
        new = self.pending.result()
        self.pending = None
        self.plans[0] = _Plan(self.t, new)
        return new[0]

    def _blend(self, old: _Plan, new: np.ndarray, start: int) -> np.ndarray:
        """The new chunk with the delay prefix frozen to the old chunk's actions and the rest of the overlap
        blended from old to new with RTC's soft mask ``w = c (e^c - 1) / (e - 1)``, ``c`` falling from 1 to 0."""
        out = new.copy()
        lo = start - old.start  # the old chunk's index for the new chunk's action 0
        overlap = min(len(new), len(old.actions) - lo)
        d = self.delay
        out[:d] = old.actions[lo:lo + d]
        n = overlap - d
        if n > 0:
            c = (n - np.arange(n)) / (n + 1)
            w = (c * np.expm1(c) / np.expm1(1.0))[:, None]
            out[d:overlap] = w * old.actions[lo + d:lo + overlap] + (1 - w) * new[d:overlap]
        return out

    def _in_background(self, obs: Observation) -> Future:
        fut: Future = Future()

        def run() -> None:
            try:
                fut.set_result(self._request(obs))
            except BaseException as e:  # noqa: BLE001 - the thread hands every outcome to the Future's waiter
                fut.set_exception(e)

        threading.Thread(target=run, daemon=True, name="dexclient-rtc").start()
        return fut


def _observation(obs: Observation | dict[str, Any], prompt: str | None, step: int) -> Observation:
    if isinstance(obs, Observation):
        return Observation(obs.images, obs.state, prompt if prompt is not None else obs.prompt,
                           obs.step if obs.step is not None else step)
    if not isinstance(obs, dict) or "images" not in obs or "state" not in obs:
        raise ValueError("observation: an Observation or a dict with 'images' and 'state' expected")
    text = prompt if prompt is not None else obs.get("prompt")
    if text is None:
        raise ValueError("observation has no prompt: pass prompt=")
    return Observation(dict(obs["images"]), np.asarray(obs["state"], np.float32), text, step)
