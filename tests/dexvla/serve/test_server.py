"""The inference server over real HTTP on 127.0.0.1: the Dexbotic request, the typed API, every kind of bad
request (each a 4xx, the server serving on), concurrency with dynamic batching, sessions, shutdown."""

from __future__ import annotations

import base64
import http.client
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import zlib

import msgpack
import numpy as np
import pytest

from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient, multipart
from dexvla.serve.protocol import Limits, encode_image, raw_image
from dexvla.serve.scripted import ScriptedSpec

from .conftest import image, running

STATE = [0.1, 0.2, 0.3, 0.5]


def expected(state, horizon=4, rate=0.01, gripper_dims=(3,), gripper=1.0):
    k = np.arange(1, horizon + 1, dtype=np.float32)[:, None]
    out = (np.asarray(state, np.float32)[None] + k * np.float32(rate)).astype(np.float32)
    out[:, list(gripper_dims)] = gripper
    return out


def post(server, path, body: bytes, ctype: str, headers=None) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("POST", path, body=body, headers={"Content-Type": ctype, **(headers or {})})
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    if resp.getheader("Content-Type", "").startswith("application/msgpack"):
        return resp.status, msgpack.unpackb(data)
    return resp.status, json.loads(data)


def get(server, path, headers=None) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", path, headers=headers or {})
    resp = conn.getresponse()
    out = resp.status, json.loads(resp.read())
    conn.close()
    return out


def form(text="pick", images=(None, None), states=STATE, first="True", extra=()) -> tuple[bytes, str]:
    parts = [("text", None, text.encode())] if text is not None else []
    if states is not None:
        parts.append(("states", None, states if isinstance(states, bytes) else json.dumps(states).encode()))
    if first is not None:
        parts.append(("episode_first_frame", None, first.encode()))
    for i, im in enumerate(images):
        parts.append(("image", f"{i}.png", im if isinstance(im, bytes) else encode_image(image(seed=i))))
    parts += list(extra)
    return multipart(parts, "b0undary"), "multipart/form-data; boundary=b0undary"


def test_dexbotic_process_frame_exactly(server):
    """The request Dexbotic's clients send (requests.post with data= and files=) and the answer's exact form."""
    requests = pytest.importorskip("requests")
    files = [("image", ("front.png", encode_image(image(seed=0)), "image/png")),
             ("image", ("wrist.jpg", encode_image(image(seed=1), "jpeg"), "image/jpeg"))]
    r = requests.post(f"{server.url}/process_frame", files=files,
                      data={"text": "pick up the cube", "states": json.dumps(STATE), "episode_first_frame": "True"})
    assert r.status_code == 200 and r.headers["Content-Type"] == "application/json"
    assert set(r.json()) == {"response"}
    np.testing.assert_allclose(np.asarray(r.json()["response"], np.float32), expected(STATE), rtol=0, atol=1e-7)


def test_info_health_and_typed_act(server):
    status, info = get(server, "/v1/info")
    assert status == 200 and info["cameras"] == ["front", "wrist"] and info["horizon"] == 4
    assert info["meaning"] == "absolute" and info["gripper_dims"] == [3] and info["action_dim"] == 4
    assert get(server, "/healthz") == (200, {"ok": True, "policy": "scripted"})
    imgs = {"front": {"format": "png", "data": base64.b64encode(encode_image(image())).decode()},
            "wrist": {"format": "raw", "shape": [8, 6, 3], "data": base64.b64encode(image(8, 6).tobytes()).decode()}}
    status, out = post(server, "/v1/act", json.dumps({"prompt": "p", "state": STATE, "images": imgs}).encode(),
                       "application/json")
    assert status == 200 and out["meaning"] == "absolute" and out["horizon"] == 4
    np.testing.assert_allclose(out["actions"], expected(STATE), atol=1e-7)
    assert {"queue_ms", "model_ms", "total_ms", "batch"} <= set(out["timings"])
    body = msgpack.packb({"prompt": "p", "state": STATE, "images": {"front": raw_image(image()),
                          "wrist": {"format": "jpeg", "data": encode_image(image(), "jpeg")}}}, use_bin_type=True)
    status, out = post(server, "/v1/act", body, "application/msgpack")
    assert status == 200
    np.testing.assert_allclose(out["actions"], expected(STATE), atol=1e-7)


def _png_of_size(w, h) -> bytes:
    return encode_image(np.zeros((h, w, 3), np.uint8))


def png_header(w: int, h: int) -> bytes:
    """A PNG that declares a w x h RGB image in its header (and carries no pixels): a decompression bomb."""
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    idat = b"IDAT" + zlib.compress(b"\x00" * 64)
    chunk = lambda c: struct.pack(">I", len(c) - 4) + c + struct.pack(">I", zlib.crc32(c))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(ihdr) + chunk(idat) + chunk(b"IEND")


def jpeg_header(w: int, h: int) -> bytes:
    """A real JPEG's header with its frame size patched to w x h (the SOF0 segment's height and width)."""
    jpg = bytearray(encode_image(np.zeros((8, 8, 3), np.uint8), "jpeg"))
    sof = jpg.index(b"\xff\xc0")
    jpg[sof + 5:sof + 9] = struct.pack(">HH", h, w)
    return bytes(jpg)


BAD_FORMS = {
    "no text": (form(text=None), 400, "'text'"),
    "no image": (form(images=()), 400, "no 'image'"),
    "one image of two": (form(images=(None,)), 400, "1 image(s) sent"),
    "states not JSON": (form(states=b"[0.1, oops"), 400, "'states': not valid JSON"),
    "states not numbers": (form(states=[0.1, "a", 0.3, 0.4]), 400, "'states'[1]: a number expected, got str"),
    "states nested deep": (form(states=b"[" * 5000 + b"]" * 5000), 400, "'states': not valid JSON"),
    "states int past float32": (form(states=b"[0, 1" + b"0" * 300 + b", 0, 0]"), 400, "'states'[1]: NaN, infinite"),
    "states float past float32": (form(states=b"[0, 0, 1e39, 0]"), 400, "'states'[2]: NaN, infinite"),
    "states NaN": (form(states=b"[NaN, 0, 0, 0]"), 400, "NaN"),
    "states too few": (form(states=[0.1, 0.2]), 400, "state has 2 values"),
    "no states": (form(states=None), 400, "needs the robot state"),
    "bad flag": (form(first="maybe"), 400, "'episode_first_frame'"),
    "corrupt image": (form(images=(b"\x89PNG\r\n\x1a\nnot really", None)), 400, "not a readable PNG/JPEG"),
    "truncated png": (form(images=(_png_of_size(64, 64)[:60], None)), 400, "not a readable"),
    "gif": (form(images=(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", None)), 415, "image 0 (0.png): not a PNG or JPEG"),
    "png bomb header": (form(images=(png_header(20000, 20000), None)), 413, "image 0 (0.png): image exceeds the limit"),
    "jpeg bomb header": (form(images=(jpeg_header(60000, 60000), None)), 413, "exceeds the limit"),
    "huge image": (form(images=(_png_of_size(3000, 3000), None)), 413, "exceeds the limit"),
    "empty image": (form(images=(b"", None)), 400, "empty image"),
}


@pytest.mark.parametrize("case", sorted(BAD_FORMS))
def test_bad_process_frame_gets_4xx_and_server_keeps_serving(case):
    (body, ctype), status, message = BAD_FORMS[case]
    with running(ScriptedSpec(cameras=["front", "wrist"], gripper_dims=[3]),
                 limits=Limits(max_image_pixels=2000 * 2000)) as server:
        got, out = post(server, "/process_frame", body, ctype)
        assert got == status and message in out["error"], out
        good = post(server, "/process_frame", *form())
        assert good[0] == 200


BAD_ACTS = {
    "not json": (b"{nope", "application/json", 400, "not valid JSON"),
    "not msgpack": (b"\xc1\xc1\xc1", "application/msgpack", 400, "not valid msgpack"),
    "array body": (b"[1, 2]", "application/json", 400, "must be an object"),
    "unknown field": (json.dumps({"prompt": "p", "images": {}, "colour": 1}).encode(), "application/json", 400,
                      "unknown field(s) 'colour'"),
    "no images": (json.dumps({"prompt": "p", "state": STATE}).encode(), "application/json", 400, "'images' is missing"),
    "missing camera": (json.dumps({"prompt": "p", "state": STATE, "images": {"front": {
        "format": "raw", "shape": [1, 1, 3], "data": base64.b64encode(b"abc").decode()}}}).encode(),
        "application/json", 400, "lacks camera(s) wrist"),
    "raw size mismatch": (json.dumps({"prompt": "p", "state": STATE, "images": {"front": {
        "format": "raw", "shape": [2, 2, 3], "data": base64.b64encode(b"abc").decode()}}}).encode(),
        "application/json", 400, "shape [2, 2, 3] needs 12"),
    "bad base64": (json.dumps({"prompt": "p", "images": {"front": {"format": "png", "data": "@@@"}}}).encode(),
                   "application/json", 400, "not valid base64"),
    "prompt not string": (json.dumps({"prompt": 3, "images": {"a": {"format": "png", "data": ""}}}).encode(),
                          "application/json", 400, "'prompt': a string"),
    "xml": (b"<obs/>", "application/xml", 415, "Content-Type"),
    "negative step": (msgpack.packb({"prompt": "p", "state": STATE, "step": -1, "images": {
        "front": raw_image(image(2, 2)), "wrist": raw_image(image(2, 2))}}), "application/msgpack", 400, "'step'"),
    "step past int64": (msgpack.packb({"prompt": "p", "state": STATE, "step": 2**63, "images": {
        "front": raw_image(image(2, 2)), "wrist": raw_image(image(2, 2))}}), "application/msgpack", 400,
        "'step': an integer in 0..2**63-1"),
    "body nested deep": (b'{"prompt": "p", "state": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "application/json",
                         400, "not valid JSON"),
    "state int past float32": (json.dumps({"prompt": "p", "state": [0, 10**300, 0, 0], "images": {
        c: {"format": "raw", "shape": [1, 1, 3], "data": "AAAA"} for c in ("front", "wrist")}}).encode(),
                               "application/json", 400, "'state'[1]: NaN, infinite"),
    "png bomb header": (msgpack.packb({"prompt": "p", "state": STATE, "images": {
        "front": {"format": "png", "data": png_header(20000, 20000)}, "wrist": raw_image(image(2, 2))}}),
        "application/msgpack", 413, "images.front: image exceeds the limit"),
    "raw image past the limit": (msgpack.packb({"prompt": "p", "state": STATE, "images": {
        "front": {"format": "raw", "shape": [30000, 30000, 3], "data": b""}, "wrist": raw_image(image(2, 2))}}),
        "application/msgpack", 413, "exceeds the limit"),
}


@pytest.mark.parametrize("case", sorted(BAD_ACTS))
def test_bad_act_gets_4xx(server, case):
    body, ctype, status, message = BAD_ACTS[case]
    got, out = post(server, "/v1/act", body, ctype)
    assert got == status and message in out["error"], out
    client = PolicyClient(server.url)
    chunk, _ = client.act(Observation({"front": image(), "wrist": image()}, np.asarray(STATE), "p"))
    np.testing.assert_allclose(chunk.actions, expected(STATE), atol=1e-7)


def test_routes_methods_sizes_token_and_truncated_bodies():
    with running(ScriptedSpec(cameras=["front", "wrist"], gripper_dims=[3]), token="s3cret",
                 limits=Limits(max_request_bytes=1_000_000)) as server:
        auth = {"Authorization": "Bearer s3cret"}
        assert get(server, "/nope", auth)[0] == 404
        assert get(server, "/v1/act", auth)[0] == 405
        assert get(server, "/healthz")[0] == 200  # health needs no token
        status, out = get(server, "/v1/info")
        assert status == 401 and "bearer token" in out["error"]
        assert get(server, "/v1/info", {"Authorization": "Bearer wrong"})[0] == 401
        big = form(images=(encode_image(image(700, 700)), encode_image(image(700, 700))))
        status, out = post(server, "/process_frame", *big, headers=auth)
        assert status == 413
        # a body shorter than its Content-Length, then the client goes away
        body, ctype = form()
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(f"POST /process_frame HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\nAuthorization: Bearer "
                      f"s3cret\r\nContent-Length: {len(body) + 500}\r\n\r\n".encode() + body[:200])
        # a request line that is garbage
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(b"\x00\x01 garbage\r\n\r\n")
            s.recv(1000)
        # a form whose multipart framing is broken
        status, out = post(server, "/process_frame", b"--b0undary\r\nContent-Disp",
                           "multipart/form-data; boundary=b0undary", headers=auth)
        assert 400 <= status < 500
        status, out = post(server, "/process_frame", *form(), headers=auth)
        assert status == 200
        np.testing.assert_allclose(out["response"], expected(STATE), atol=1e-7)


def test_with_a_token_every_refusal_is_401_first():
    """An unauthenticated caller learns nothing of what exists: wrong method, unknown route, oversized body, bad
    media type all answer 401; two Authorization headers are refused even when both are right."""
    with running(ScriptedSpec(cameras=["front", "wrist"], gripper_dims=[3]), token="s3cret",
                 limits=Limits(max_request_bytes=1_000_000)) as server:
        for request in (b"GET /nope HTTP/1.1\r\nHost: x\r\n\r\n",
                        b"GET /v1/act HTTP/1.1\r\nHost: x\r\n\r\n",
                        b"DELETE /v1/info HTTP/1.1\r\nHost: x\r\n\r\n",
                        b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999999\r\n\r\n",
                        b"POST /v1/act HTTP/1.1\r\nHost: x\r\n\r\n",
                        b"POST /v1/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cre\r\nContent-Type: text/xml\r\n"
                        b"Content-Length: 2\r\n\r\n{}",
                        b"GET /v1/info HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cret\r\n"
                        b"Authorization: Bearer s3cret\r\n\r\n"):
            ((status, _, out),) = exchange(server.port, request)
            assert status == 401, (request, out)
        ((status, _, out),) = exchange(server.port, b"GET /v1/info HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cret"
                                                    b"\r\nAuthorization: Bearer s3cret\r\n\r\n")
        assert "two Authorization headers" in json.loads(out)["error"]
        assert get(server, "/nope", {"Authorization": "Bearer s3cret"})[0] == 404
        assert get(server, "/v1/info", {"Authorization": "Bearer s3cret"})[0] == 200


def exchange(port: int, data: bytes) -> list[tuple[int, dict, bytes]]:
    from .test_http import exchange as raw_exchange

    return raw_exchange(port, data)


def test_policy_failure_is_500_and_the_server_lives_on():
    with running(ScriptedSpec(cameras=["front", "wrist"], fault="error", fault_after=1)) as server:
        assert post(server, "/process_frame", *form())[0] == 200
        status, out = post(server, "/process_frame", *form())
        assert status == 500 and "scripted fault" in out["error"]
        assert get(server, "/healthz")[0] == 200


def test_concurrent_clients_with_dynamic_batching():
    spec = ScriptedSpec(cameras=["front"], gripper_dims=[], latency_s=0.002)
    with running(spec, max_batch=8, batch_wait_ms=5) as server:
        results, errors = {}, []

        def worker(i):
            try:
                c = PolicyClient(server.url)
                for j in range(5):
                    state = np.full(4, i + j / 10, np.float32)
                    chunk, t = c.act(Observation({"front": image(16, 16)}, state, "p"))
                    results[(i, j)] = (chunk.actions, state, t["batch"])
                c.close()
            except Exception as e:  # noqa: BLE001 - reported below  # pragma: no cover
                errors.append(e)

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(16)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert not errors and len(results) == 80
        for actions, state, _ in results.values():  # every client got the answer to its own observation
            np.testing.assert_allclose(actions, expected(state, gripper_dims=()), atol=1e-6)
        assert max(b for *_, b in results.values()) > 1  # concurrent requests were batched
        assert server.queue.batches < 80


def test_sessions_keep_their_own_episode_state():
    """A stateful policy (its chunk shifts by the session's step count) serves interleaved episodes."""
    with running(ScriptedSpec(cameras=["front"], gripper_dims=[], stateful=True)) as server:
        a, b = PolicyClient(server.url, session="a"), PolicyClient(server.url, session="b")
        obs = Observation({"front": image(8, 8)}, np.zeros(4, np.float32), "p")

        def first(c, reset=False):
            return round(float(c.act(obs, reset=reset)[0].actions[0, 0]) / 0.01)

        assert [first(a, True), first(a), first(b, True), first(a), first(b), first(b), first(a, True)] == \
            [1, 2, 1, 3, 2, 3, 1]


def test_sigterm_shuts_the_server_down_cleanly():
    proc = subprocess.Popen([sys.executable, "-m", "dexvla", "serve", "--port", "0", "--scripted", '{"horizon": 2}'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving scripted"), line + proc.stderr.read()
        url = line.split(" on ")[-1].strip()
        assert PolicyClient(url).health()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        proc.kill()


def test_serve_cli_errors(tmp_path):
    def run(*a):
        return subprocess.run([sys.executable, "-m", "dexvla", "serve", *a], capture_output=True, text=True, timeout=60)

    r = run(str(tmp_path / "missing"))
    assert r.returncode == 2 and "not a checkpoint folder" in r.stderr
    r = run("--scripted", '{"fault": "explode"}')
    assert r.returncode == 2 and "fault must be one of" in r.stderr
    r = run(str(tmp_path))
    assert r.returncode == 2 and "exp.json" in r.stderr
    with running() as server:  # the port is taken
        r = run("--scripted", "{}", "--port", str(server.port))
        assert r.returncode == 2 and "cannot bind" in r.stderr
