"""HTTP behaviour of the real server (the asyncio + httptools transport under the routes) over sockets:
keep-alive, pipelining, HTTP/1.0, Expect: 100-continue, chunked bodies, no Nagle stalls, oversized bodies answered
(not reset) while the client is still sending, malformed requests answered 4xx with the server serving on, slow
senders and clients that do not read, a bounded set of request threads that idle keep-alive connections do not
hold, and a shutdown that answers the request in progress."""

from __future__ import annotations

import contextlib
import http.client
import json
import socket
import statistics
import threading
import time

import numpy as np
import pytest

from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dexvla.serve.protocol import Limits
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig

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


def test_keep_alive_one_connection_many_requests_without_nagle_stalls():
    with running(SPEC) as server:
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
        conn.connect()
        sock = conn.sock
        body, ctype = form()
        times = []
        for i in range(40):
            path = ("/healthz", "/process_frame", "/v1/info", "/process_frame")[i % 4]
            t0 = time.perf_counter()
            if path == "/process_frame":
                conn.request("POST", path, body=body, headers={"Content-Type": ctype})
            else:
                conn.request("GET", path)
            resp = conn.getresponse()
            data = resp.read()
            times.append(time.perf_counter() - t0)
            assert resp.status == 200 and not resp.will_close, data
        assert conn.sock is sock  # never reconnected
        np.testing.assert_allclose(json.loads(data)["response"], expected(STATE), atol=1e-7)
        # an answer is two writes (head, body): with Nagle's algorithm on, the second would wait for the
        # client's delayed ACK (40 ms on Linux) on every request
        assert statistics.median(times) < 0.02, times
        conn.close()


def test_requests_session_and_requests_post():
    requests = pytest.importorskip("requests")
    files = [("image", ("front.png", _png(0), "image/png")), ("image", ("wrist.png", _png(1)))]
    data = {"text": "pick", "states": json.dumps(STATE), "episode_first_frame": "False"}
    with running(SPEC) as server:
        with requests.Session() as s:
            for _ in range(3):
                r = s.post(f"{server.url}/process_frame", files=files, data=data)
                assert r.status_code == 200 and r.headers.get("Connection", "").lower() != "close"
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
        assert not closed_after(server.port, get.format("HTTP/1.0", "Connection: Keep-Alive\r\n").encode())
        assert not closed_after(server.port, get.format("HTTP/1.1", "").encode())
        ((status, _, out),) = exchange(server.port, get.format("HTTP/1.0", "").encode())
        assert status == 200 and json.loads(out)["ok"]


def test_expect_100_continue():
    """``100 Continue`` comes before the body is sent; a body refused from its declared size gets the 413 instead
    (the client need not send it at all)."""
    with running(SPEC, limits=Limits(max_request_bytes=1_000_000)) as server:
        body, ctype = form()
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(raw_post("/process_frame", body, ctype, "Expect: 100-continue\r\n")[:-len(body)])
            f = s.makefile("rb")
            assert f.readline() + f.readline() == b"HTTP/1.1 100 Continue\r\n\r\n"
            s.sendall(body)
            assert int(f.readline().split()[1]) == 200
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            big = raw_post("/process_frame", b"x" * 1_500_000, ctype, "Expect: 100-continue\r\n")
            s.sendall(big[:-1_500_000])
            f = s.makefile("rb")
            assert int(f.readline().split()[1]) == 413


def test_chunked_bodies():
    with running(SPEC) as server:
        obs = json.dumps({"prompt": "p", "state": STATE, "images": {
            c: {"format": "raw", "shape": [2, 2, 3], "data": "AAAAAAAAAAAAAAAA"} for c in ("front", "wrist")}}).encode()
        chunks = b"".join(b"%x;ext=1\r\n%s\r\n" % (len(obs[i:i + 50]), obs[i:i + 50]) for i in range(0, len(obs), 50))
        head = (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n")
        ((status, _, out),) = exchange(server.port, head + chunks + b"0\r\n\r\n")
        assert status == 200, out
        np.testing.assert_allclose(json.loads(out)["actions"], expected(STATE), atol=1e-7)
        for bad in (b"zz\r\nabc\r\n0\r\n\r\n", b"3\r\nabcXX0\r\n\r\n"):
            ((status, _, out),) = exchange(server.port, head + bad)
            assert status == 400 and "malformed chunked body" in json.loads(out)["error"], out
        assert PolicyClient(server.url).health()


def test_oversized_bodies_are_answered_while_the_client_is_still_sending():
    """A client that sends its whole body before it reads (``requests``, ``http.client``) gets the 413, not a
    reset connection: the server reads the rest of the refused body after answering."""
    with running(SPEC, limits=Limits(max_request_bytes=1_000_000)) as server:
        for size in (3_000_000, 30_000_000):
            for _ in range(3):
                conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
                conn.request("POST", "/process_frame", body=bytes(size),
                             headers={"Content-Type": "multipart/form-data; boundary=b"})
                resp = conn.getresponse()
                out = json.loads(resp.read())
                conn.close()
                assert resp.status == 413 and f"{size} bytes exceeds the limit of 1000000" in out["error"]
        # a chunked body over the limit: the same
        head = (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n")
        piece = b"%x\r\n%s\r\n" % (100_000, b"a" * 100_000)
        ((status, headers, out),) = exchange(server.port, head + piece * 15 + b"0\r\n\r\n")
        assert status == 413 and "exceeds the limit" in json.loads(out)["error"] and headers["connection"] == "close"
        assert post_ok(server)


def post_ok(server) -> bool:
    body, ctype = form()
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("POST", "/process_frame", body=body, headers={"Content-Type": ctype})
    resp = conn.getresponse()
    ok = resp.status == 200 and "response" in json.loads(resp.read())
    conn.close()
    return ok


BAD_REQUESTS = {  # every refusal is a JSON error; message None: the status alone is checked
    "garbage request line": (b"\x00\x01 garbage\r\n\r\n", 400, "malformed request"),
    "no version": (b"GET /healthz\r\n\r\n", 400, "malformed request"),
    "no Host": (b"GET /healthz HTTP/1.1\r\n\r\n", 400, "Host"),
    "HTTP/2.0": (b"GET /healthz HTTP/2.0\r\nHost: x\r\n\r\n", 505, "HTTP/2.0 is not served"),
    "header without colon": (b"GET /healthz HTTP/1.1\r\nHost x\r\n\r\n", 400, "Invalid header token"),
    "Content-Length not a number": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 1e3\r\n\r\n", 400,
                                    "Invalid character in Content-Length"),
    "negative Content-Length": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: -1\r\n\r\n", 400,
                                "Invalid character in Content-Length"),
    "two Content-Lengths": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 1\r\nContent-Length: 2\r\n\r\n",
                            400, "Duplicate Content-Length"),
    "Content-Length and chunked": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 1\r\n"
                                   b"Transfer-Encoding: chunked\r\n\r\n", 400,
                                   "Transfer-Encoding can't be present with Content-Length"),
    "gzip transfer coding": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: gzip\r\n\r\n", 501,
                             "Transfer-Encoding"),
    "huge head in one read": (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 70_000 + b"\r\n\r\n", 431,
                              "exceeds the limit of 65536"),
    "huge head, never ended": (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 300_000, 431, None),
    "body over the limit, not sent": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999999\r\n\r\n",
                                      413, "exceeds the limit"),
    "POST without a length": (b"POST /v1/act HTTP/1.1\r\nHost: x\r\n\r\n", 411, "needs a Content-Length"),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_malformed_requests_get_4xx_and_the_server_serves_on(case):
    data, status, message = BAD_REQUESTS[case]
    with running(SPEC) as server:
        ((got, _, out),) = exchange(server.port, data)
        assert got == status, out
        error = json.loads(out)["error"]
        assert message is None or message in error, out
        assert PolicyClient(server.url).health() and post_ok(server)


@pytest.mark.parametrize("cut", ["head", "body"])
def test_a_request_cut_short_by_a_half_close_gets_400(cut):
    """A client that ends its side (shutdown(SHUT_WR)) in the middle of a request still reads why."""
    body, ctype = form()
    data = raw_post("/process_frame", body, ctype)
    data = data[:40] if cut == "head" else data[:-100]
    with running(SPEC) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
            answer = s.makefile("rb").read()
        assert answer.startswith(b"HTTP/1.1 400 ") and b"malformed" in answer, answer
        assert post_ok(server)


def test_a_path_with_a_query_and_percent_escapes():
    with running(SPEC) as server:
        ((status, _, out),) = exchange(server.port, b"GET /heal%74hz?x=1 HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 200 and json.loads(out)["ok"]


def test_idle_keep_alive_connections_hold_no_request_thread():
    """One request thread; five clients keep their connections open between requests, and each still gets
    served at once (a thread per connection would leave all but one waiting)."""
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[]), threads=1) as server:
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
        clients = [PolicyClient(server.url, timeout=5) for _ in range(5)]
        for _ in range(3):
            for c in clients:
                np.testing.assert_allclose(c.act(obs)[0].actions, expected(np.zeros(4), gripper_dims=()), atol=1e-7)
        socks = [c.conn.sock for c in clients]
        for c, s in zip(clients, socks):  # the same connections throughout
            c.act(obs)
            assert c.conn.sock is s


def test_more_clients_than_request_threads_wait_for_one():
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[], latency_s=0.2), threads=1) as server:
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
        results, errors = [], []

        def one() -> None:
            try:
                results.append(PolicyClient(server.url, timeout=10).act(obs)[0].actions)
            except Exception as e:  # noqa: BLE001 - reported below  # pragma: no cover
                errors.append(e)

        threads = [threading.Thread(target=one) for _ in range(4)]
        t0 = time.monotonic()
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert not errors and len(results) == 4
        assert time.monotonic() - t0 >= 0.75  # one at a time: 4 x 0.2 s


def test_past_the_keep_alive_limit_answers_close_their_connections():
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[]), max_connections=2) as server:
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
        clients = [PolicyClient(server.url) for _ in range(4)]
        for _ in range(3):  # each client still gets its answers: one that was closed reconnects
            for c in clients:
                np.testing.assert_allclose(c.act(obs)[0].actions, expected(np.zeros(4), gripper_dims=()), atol=1e-7)
        assert sum(c.conn is not None for c in clients) <= 2  # the others were told to close


class SlowSender(threading.Thread):
    """A client that sends its request one byte every ``interval`` seconds (head, then body) until stopped."""

    def __init__(self, port: int, data: bytes, interval: float = 0.2):
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.data, self.interval = data, interval
        self.stopped = threading.Event()
        self.answer = b""

    def run(self) -> None:
        try:
            for i in range(len(self.data)):
                if self.stopped.wait(self.interval):
                    return
                self.sock.sendall(self.data[i:i + 1])
        except OSError:  # the server closed it
            pass

    def read_answer(self) -> bytes:
        self.sock.settimeout(5)
        try:
            while chunk := self.sock.recv(65536):
                self.answer += chunk
        except OSError:
            pass
        return self.answer

    def stop(self) -> None:
        self.stopped.set()
        self.sock.close()


def test_slow_senders_cannot_starve_the_others():
    """Twice as many slow senders as request threads (half dribbling their heads, half their bodies) hold no
    request thread: valid requests keep being answered within a second; each slow sender gets a 408 and its
    connection closed once its request's deadline passes."""
    threads = 4
    with running(SPEC, threads=threads, request_timeout_s=3.0) as server:
        body, ctype = form()
        heads = [SlowSender(server.port, raw_post("/process_frame", body, ctype)) for _ in range(threads)]
        bodies = []
        for _ in range(threads):
            s = SlowSender(server.port, raw_post("/process_frame", body, ctype)[-len(body):])
            s.sock.sendall(raw_post("/process_frame", body, ctype)[:-len(body)])  # the whole head at once
            bodies.append(s)
        slow = heads + bodies
        try:
            [s.start() for s in slow]
            time.sleep(0.5)  # every slow sender is in
            worst, t_end = 0.0, time.monotonic() + 2.0
            while time.monotonic() < t_end:
                t0 = time.monotonic()
                assert post_ok(server)
                worst = max(worst, time.monotonic() - t0)
            assert worst < 1.0, worst
            for s in slow:
                answer = s.read_answer()  # the deadline (3 s from the first byte) passes: 408, then closed
                assert answer.startswith(b"HTTP/1.1 408 "), answer[:200]
                assert b"did not arrive whole within 3 s" in answer
        finally:
            [s.stop() for s in slow]
        assert post_ok(server)


def test_a_client_that_never_reads_its_answer_is_dropped():
    """A client pipelining requests without reading the answers holds its connection only until the answers back
    up past the deadline (then it is reset); the server serves the others meanwhile."""
    with running(SPEC, request_timeout_s=1.0) as server:
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the answers back up sooner
        request = b"GET /v1/info HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 4000 + b"\r\n\r\n"

        def flood() -> None:
            try:
                while True:
                    sock.sendall(request * 50)
            except OSError:
                pass

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        # the answers back up only once the server's send buffer (autotuned up to 4 MB) is full: thousands of
        # requests, a few seconds alone, far longer on a loaded machine
        t_end = time.monotonic() + 120
        while not server.http.connections and time.monotonic() < t_end:
            time.sleep(0.05)
        flooding = set(server.http.connections)  # the flood's connection, as the server holds it
        assert len(flooding) == 1
        while flooding & server.http.connections and time.monotonic() < t_end:
            assert post_ok(server)
        assert not flooding & server.http.connections  # the server let go of it
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)
        t.join(timeout=5)
        sock.close()


def test_shutdown_answers_the_request_in_progress():
    spec = ScriptedSpec(cameras=["front"], gripper_dims=[], latency_s=1.0)
    server = PolicyServer(ScriptedPolicy(spec), ServeConfig(port=0)).start()
    obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")
    client = PolicyClient(server.url, timeout=10)
    client.info()  # act() reads it after the answer
    got = []
    t = threading.Thread(target=lambda: got.append(client.act(obs)[0]))
    t.start()
    time.sleep(0.3)  # the request is in (the policy takes 1 s)
    t0 = time.monotonic()
    server.shutdown()
    t.join()
    assert len(got) == 1 and time.monotonic() - t0 < 5
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=1)
