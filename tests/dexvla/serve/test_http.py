"""The server's HTTP/1.1 transport over real sockets: keep-alive, pipelining, HTTP/1.0, Expect: 100-continue,
chunked bodies, TCP_NODELAY, the connection limit, and malformed heads answered 4xx with the server serving on."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import numpy as np
import pytest

from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dexvla.serve.scripted import ScriptedSpec

from .conftest import image, running
from .test_server import STATE, expected, form

SPEC = ScriptedSpec(cameras=["front", "wrist"], gripper_dims=[3])


def exchange(port: int, data: bytes, answers: int = 1, timeout: float = 5.0) -> list[tuple[int, dict, bytes]]:
    """Send raw bytes, read ``answers`` responses: (status, lower-case headers, body) each."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        f = s.makefile("rb")
        out = []
        for _ in range(answers):
            status = int(f.readline().split()[1])
            headers = {}
            while (line := f.readline().rstrip(b"\r\n")):
                k, _, v = line.decode().partition(":")
                headers[k.strip().lower()] = v.strip()
            out.append((status, headers, f.read(int(headers.get("content-length", 0)))))
        return out


def closed_after(port: int, data: bytes) -> bool:
    """Whether the server closes the connection after answering ``data``."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(data)
        buf = b""
        while True:
            try:
                chunk = s.recv(65536)
            except socket.timeout:
                return False
            if not chunk:
                return True
            buf += chunk
            if b"\r\n\r\n" in buf:
                s.settimeout(0.5)


def raw_post(path: str, body: bytes, ctype: str, extra: str = "", version: str = "HTTP/1.1") -> bytes:
    return (f"POST {path} {version}\r\nHost: x\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n{extra}"
            f"\r\n").encode() + body


def test_keep_alive_one_connection_many_requests():
    with running(SPEC) as server:
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
        conn.connect()
        sock = conn.sock
        body, ctype = form()
        for path in ("/healthz", "/process_frame", "/v1/info", "/process_frame"):
            if path == "/process_frame":
                conn.request("POST", path, body=body, headers={"Content-Type": ctype})
            else:
                conn.request("GET", path)
            resp = conn.getresponse()
            data = resp.read()
            assert resp.status == 200 and resp.getheader("Connection") == "keep-alive", data
        assert conn.sock is sock  # never reconnected
        np.testing.assert_allclose(json.loads(data)["response"], expected(STATE), atol=1e-7)
        (c,) = server.http.connections  # the server side of it
        assert c.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
        conn.close()


def test_requests_session_and_requests_post():
    requests = pytest.importorskip("requests")
    files = [("image", ("front.png", _png(0), "image/png")), ("image", ("wrist.png", _png(1)))]
    data = {"text": "pick", "states": json.dumps(STATE), "episode_first_frame": "False"}
    with running(SPEC) as server:
        with requests.Session() as s:
            for _ in range(3):
                r = s.post(f"{server.url}/process_frame", files=files, data=data)
                assert r.status_code == 200 and r.headers["Connection"] == "keep-alive"
        r = requests.post(f"{server.url}/process_frame", files=files, data=data)
        np.testing.assert_allclose(r.json()["response"], expected(STATE), atol=1e-7)


def _png(seed: int) -> bytes:
    from dexvla.serve.protocol import encode_image

    return encode_image(image(seed=seed))


def test_pipelined_requests_are_answered_in_order():
    with running(SPEC) as server:
        body, ctype = form()
        data = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n" + raw_post("/process_frame", body, ctype) + \
            b"GET /v1/info HTTP/1.1\r\nHost: x\r\n\r\n"
        (s1, _, b1), (s2, _, b2), (s3, _, b3) = exchange(server.port, data, answers=3)
        assert (s1, s2, s3) == (200, 200, 200)
        assert json.loads(b1)["ok"] and "response" in json.loads(b2) and json.loads(b3)["cameras"] == ["front", "wrist"]


def test_connection_close_and_http_1_0():
    with running(SPEC) as server:
        get = "GET /healthz {}\r\nHost: x\r\n{}\r\n"
        assert closed_after(server.port, get.format("HTTP/1.1", "Connection: close\r\n").encode())
        assert closed_after(server.port, get.format("HTTP/1.0", "").encode())
        assert not closed_after(server.port, get.format("HTTP/1.0", "Connection: keep-alive\r\n").encode())
        assert not closed_after(server.port, get.format("HTTP/1.1", "").encode())
        ((status, headers, _),) = exchange(server.port, get.format("HTTP/1.0", "").encode())
        assert status == 200 and headers["connection"] == "close"


def test_expect_100_continue():
    with running(SPEC) as server:
        body, ctype = form()
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(raw_post("/process_frame", b"", ctype, "Expect: 100-continue\r\n").replace(
                b"Content-Length: 0", f"Content-Length: {len(body)}".encode()))
            assert s.recv(100) == b"HTTP/1.1 100 Continue\r\n\r\n"  # before any byte of the body is sent
            s.sendall(body)
            f = s.makefile("rb")
            assert f.readline().startswith(b"HTTP/1.1 200 OK")
        # too large: refused at once, no 100 Continue
        head = f"POST /process_frame HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\nContent-Length: 99999999\r\n" \
               "Expect: 100-continue\r\n\r\n"
        ((status, _, out),) = exchange(server.port, head.encode())
        assert status == 413 and b"exceeds the limit" in out


def test_chunked_bodies():
    with running(SPEC) as server:
        obs = json.dumps({"prompt": "p", "state": STATE, "images": {
            c: {"format": "raw", "shape": [2, 2, 3], "data": "AAAAAAAAAAAAAAAA"} for c in ("front", "wrist")}}).encode()
        chunks = b"".join(b"%x;ext=1\r\n%s\r\n" % (len(obs[i:i + 50]), obs[i:i + 50]) for i in range(0, len(obs), 50))
        head = (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n")
        ((status, _, out),) = exchange(server.port, head + chunks + b"0\r\nX-Trailer: 1\r\n\r\n")
        assert status == 200, out
        np.testing.assert_allclose(json.loads(out)["actions"], expected(STATE), atol=1e-7)
        ((status, _, out),) = exchange(server.port, head + b"zz\r\nabc\r\n0\r\n\r\n")
        assert status == 400 and b"chunk size" in out
        ((status, _, out),) = exchange(server.port, head + b"3\r\nabcXX0\r\n\r\n")
        assert status == 400 and b"not followed by CRLF" in out


BAD_HEADS = {
    "garbage request line": (b"\x00\x01 garbage\r\n\r\n", 400, "malformed request line"),
    "no version": (b"GET /healthz\r\n\r\n", 400, "malformed request line"),
    "HTTP/2.0": (b"GET /healthz HTTP/2.0\r\n\r\n", 505, "not supported"),
    "header without colon": (b"GET /healthz HTTP/1.1\r\nHost x\r\n\r\n", 400, "malformed header line"),
    "folded header": (b"GET /healthz HTTP/1.1\r\nX-A: 1\r\n  2\r\n\r\n", 400, "malformed header line"),
    "Content-Length not a number": (b"POST /v1/act HTTP/1.1\r\nContent-Length: 1e3\r\n\r\n", 400, "not a number"),
    "negative Content-Length": (b"POST /v1/act HTTP/1.1\r\nContent-Length: -1\r\n\r\n", 400, "not a number"),
    "two Content-Lengths": (b"POST /v1/act HTTP/1.1\r\nContent-Length: 1\r\nContent-Length: 2\r\n\r\nab", 400,
                            "conflicting Content-Length"),
    "Content-Length and chunked": (b"POST /v1/act HTTP/1.1\r\nContent-Length: 1\r\nTransfer-Encoding: chunked\r\n\r\n",
                                   400, "both Transfer-Encoding and Content-Length"),
    "gzip transfer coding": (b"POST /v1/act HTTP/1.1\r\nTransfer-Encoding: gzip\r\n\r\n", 501, "not supported"),
    "unknown expectation": (b"POST /v1/act HTTP/1.1\r\nContent-Length: 2\r\nExpect: magic\r\n\r\n{}", 417, "Expect"),
    "huge head": (b"GET /healthz HTTP/1.1\r\nX-Pad: " + b"a" * 70_000 + b"\r\n\r\n", 431, "request head exceeds"),
    "too many headers": (b"GET /healthz HTTP/1.1\r\n" + b"X-A: 1\r\n" * 101 + b"\r\n", 431, "more than 100 headers"),
    "body over the limit": (b"POST /v1/act HTTP/1.1\r\nContent-Length: 99999999999\r\n\r\n", 413, "exceeds the limit"),
}


@pytest.mark.parametrize("case", sorted(BAD_HEADS))
def test_malformed_heads_get_4xx_and_the_server_serves_on(case):
    data, status, message = BAD_HEADS[case]
    with running(SPEC) as server:
        ((got, headers, out),) = exchange(server.port, data)
        assert got == status and message in json.loads(out)["error"], out
        assert headers["connection"] == "close"
        assert PolicyClient(server.url).health()


def test_stray_line_ends_between_requests_and_a_path_with_a_query():
    with running(SPEC) as server:
        ((status, _, out),) = exchange(server.port, b"\r\n\r\nGET /heal%74hz?x=1 HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 200 and json.loads(out)["ok"]


def test_at_the_connection_limit_the_longest_idle_connection_makes_room():
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[]), threads=2) as server:
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
        clients = [PolicyClient(server.url) for _ in range(3)]
        for c in clients:  # the third connection pushes the first (idle) one out
            c.act(obs)
        assert len(server.http.connections) == 2
        for c in clients:  # each client still gets its answers: the evicted one reconnects
            np.testing.assert_allclose(c.act(obs)[0].actions, expected(np.zeros(4), gripper_dims=()), atol=1e-7)


def test_at_the_connection_limit_with_nothing_idle_a_newcomer_gets_503():
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[], latency_s=1.0), threads=1) as server:
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
        busy = threading.Thread(target=lambda: PolicyClient(server.url).act(obs))
        busy.start()
        deadline = time.monotonic() + 5
        while not server.http.connections:
            assert time.monotonic() < deadline, "the first client never connected"
            time.sleep(0.01)
        time.sleep(0.2)  # its request is in (the policy takes 1 s to answer)
        ((status, _, out),) = exchange(server.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 503 and b"server busy" in out
        busy.join()
