"""Inference-service overhead on loopback (issue #5), with a ratio against a Flask server of the kind Dexbotic
runs (its ``/process_frame`` handled by Flask's threaded development server, same image decoding).

    python bench/serve_overhead.py [--requests 300] [--clients 16] [--seconds 5] [--slow 32] [--fuzz 1000]
                                   [--baseline LABEL=DIR ...]

The policy is the scripted one (its model time, ~0.01 ms, is subtracted), so what is measured is the service:
HTTP, multipart or msgpack parsing, PNG decoding of one 224x224 image (random pixels: the largest PNG),
validation, the inference queue, and the answer. Every server runs in a process of its own: ``dexvla serve
--scripted``, the Flask peer (this file with ``--peer PORT``; ``pip install -e ".[bench]"`` brings Flask), and
with ``--baseline LABEL=DIR`` ``dexvla serve`` from another checkout (e.g. ``git worktree add /tmp/old COMMIT``),
to compare with an older server in the same run. Clients build their requests once (client-side PNG encoding is
not the service's). Reports the median round trip minus model time for one client,
and requests/s with N concurrent clients. Two clients send ``/process_frame``:

- ``PolicyClient`` (dexvla's own, ``http.client``): one HTTP/1.1 connection per client, kept alive while the
  server allows it (ours does; werkzeug's development server, the peer's, closes every connection), the same
  multipart body as ``requests`` builds. Its own cost is small, so its figure is the service overhead.
- ``requests.post(files=..., data=...)``, exactly what Dexbotic's clients call: a new connection per request
  and the library's own per-request work. ``requests.get /healthz`` (which costs the server almost nothing)
  is printed as that client's floor.

Two figures of the service under a hostile world, for every server:

- **slow senders**: ``--slow`` connections (2x dexvla's 16 request threads by default) each send a
  ``/process_frame`` request one byte every 0.2 s, while one PolicyClient measures its round trips; the
  median, p99 and worst of those (a server that gives slow senders a thread each answers no one else).
- **memory under malformed traffic**: the server's RSS (psutil) before, and after each of two rounds of a
  fuzz corpus (``--fuzz`` requests of every kind of malformation, the same seeded corpus each round, one
  connection each, see :func:`fuzz_corpus`); 5xx answers and dead servers are counted.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dexvla.serve.protocol import decode_image, encode_image, Limits
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec

SPEC = ScriptedSpec(state_dim=7, horizon=16, gripper_dims=[6], cameras=["front"])
IMAGE = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
STATE = np.linspace(-0.5, 0.5, 7).astype(np.float32)


def flask_peer(port: int) -> None:
    """A Dexbotic-style Flask app: request.form / request.files, PIL decode, the same scripted policy."""
    import logging

    from flask import Flask, jsonify, request
    from werkzeug.serving import make_server

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    app, policy = Flask("peer"), ScriptedPolicy(SPEC)

    @app.route("/process_frame", methods=["POST"])
    def process_frame():  # noqa: ANN202
        images = [decode_image(f.read(), "image", Limits()) for f in request.files.getlist("image")]
        states = np.asarray(json.loads(request.form["states"]), np.float32)
        chunk = policy.act_batch([Observation({"front": images[0]}, states, request.form["text"])])[0]
        return jsonify({"response": chunk.actions.tolist()})

    server = make_server("127.0.0.1", port, app, threaded=True)
    print("serving", flush=True)
    server.serve_forever()


def form_body(png: bytes, states: bytes, boundary: str = "b0undary") -> bytes:
    from dexvla.serve.client import multipart

    return multipart([("text", None, b"pick up the cube"), ("states", None, states),
                      ("episode_first_frame", None, b"False"), ("image", "image_0.png", png)], boundary)


def fuzz_corpus(n: int, seed: int = 0) -> list[bytes]:
    """``n`` raw HTTP requests, each malformed in one of many ways (every route, both request styles): random
    bytes, broken request lines and headers, lying Content-Lengths, truncated and mangled multipart forms, images
    that are not images or declare 20000x20000 pixels, states nested deep or past float32, wrong JSON/msgpack."""
    import struct
    import zlib

    import msgpack

    rng = np.random.default_rng(seed)
    png = encode_image(IMAGE)
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0)
    bomb = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr))
    good_states = json.dumps(STATE.tolist()).encode()

    def post(path: str, body: bytes, ctype: str, length: int | None = None) -> bytes:
        return (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\n"
                f"Content-Length: {len(body) if length is None else length}\r\nConnection: close\r\n\r\n"
                ).encode() + body

    form_type = "multipart/form-data; boundary=b0undary"
    act = lambda obj: post("/v1/act", msgpack.packb(obj, use_bin_type=True), "application/msgpack")  # noqa: E731
    raw = {"format": "raw", "shape": [224, 224, 3], "data": IMAGE.tobytes()}
    makers = [
        lambda: bytes(rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8)),
        lambda: b"GET /" + bytes(rng.integers(33, 127, int(rng.integers(1, 200)), dtype=np.uint8))
        + b" HTTP/1.1\r\n\r\n",
        lambda: b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * int(rng.integers(1, 100_000)) + b"\r\n\r\n",
        lambda: post("/process_frame", form_body(png, good_states), form_type, length=int(rng.integers(0, 10**9))),
        lambda: post("/process_frame", form_body(png, good_states)[:int(rng.integers(1, len(png)))], form_type),
        lambda: post("/process_frame", form_body(png[:int(rng.integers(1, len(png)))], good_states), form_type),
        lambda: post("/process_frame", form_body(bytes(rng.integers(0, 256, len(png), dtype=np.uint8)), good_states),
                     form_type),
        lambda: post("/process_frame", form_body(bomb, good_states), form_type),
        lambda: post("/process_frame", form_body(png, b"[" * 5000 + b"]" * 5000), form_type),
        lambda: post("/process_frame", form_body(png, b"[1" + b"0" * 400 + b", 0, 0, 0, 0, 0, 0]"), form_type),
        lambda: post("/process_frame", form_body(png, good_states), "multipart/form-data; boundary=other"),
        lambda: post("/v1/act", b"{" * int(rng.integers(1, 50_000)), "application/json"),
        lambda: post("/v1/act", bytes(rng.integers(0, 256, 5000, dtype=np.uint8)), "application/msgpack"),
        lambda: act({"prompt": "p", "state": STATE.tolist(), "images": {"front": {"format": "png", "data": bomb}}}),
        lambda: act({"prompt": "p", "state": STATE.tolist(), "step": 2**64 - 1, "images": {"front": raw}}),
        lambda: act({"prompt": "p", "state": [2**63] * 7, "images": {"front": raw}}),
        lambda: act({"prompt": "p" * 10_000, "state": STATE.tolist(), "images": {"front": raw}}),
        lambda: act({"prompt": "p", "state": STATE.tolist(), "images": {"front": {**raw, "shape": [224, 223, 3]}}}),
    ]
    return [makers[i % len(makers)]() for i in rng.permutation(n)]


def send_raw(url: str, data: bytes) -> int:
    """Send one raw request on a new connection; its status (0: no answer)."""
    import socket

    host, port = url.split("//")[1].split(":")
    try:
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)  # all of it sent: a server waiting for the rest of a cut request sees EOF
            head = s.recv(64)
    except OSError:
        return 0
    try:
        return int(head.split()[1])
    except (IndexError, ValueError):
        return 0


def fuzz_memory(url: str, pid: int, corpus: list[bytes]) -> dict[str, float]:
    """RSS of the server process before and after each of two rounds of ``corpus``; 5xx and unanswered counts."""
    import psutil

    proc = psutil.Process(pid)
    out = {"rss_mb_before": proc.memory_info().rss / 2**20}
    for r in (1, 2):
        statuses = [send_raw(url, data) for data in corpus]
        out[f"rss_mb_after_round_{r}"] = proc.memory_info().rss / 2**20
        out[f"5xx_round_{r}"] = sum(s >= 500 for s in statuses)
        out[f"unanswered_round_{r}"] = sum(s == 0 for s in statuses)
    out["alive"] = proc.is_running() and send_raw(url, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n") > 0
    return out


def slow_senders(url: str, n: int, requests: int, png: bytes) -> dict[str, float]:
    """Round trips of one client while ``n`` connections each send a request one byte every 0.2 s."""
    import socket

    host, port = url.split("//")[1].split(":")
    body = form_body(png, json.dumps(STATE.tolist()).encode())
    data = (f"POST /process_frame HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b0undary\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode() + body
    stop = threading.Event()

    def dribble() -> None:
        try:
            with socket.create_connection((host, int(port)), timeout=30) as s:
                for i in range(len(data)):
                    if stop.wait(0.2):
                        return
                    s.sendall(data[i:i + 1])
        except OSError:
            pass

    threads = [threading.Thread(target=dribble, daemon=True) for _ in range(n)]
    [t.start() for t in threads]
    time.sleep(1.0)
    lat, failed = [], 0
    client = PolicyClient(url, timeout=10)
    for _ in range(requests):
        t0 = time.perf_counter()
        try:
            client.process_frame([], "pick up the cube", STATE, encoded=[png])
            lat.append((time.perf_counter() - t0) * 1000)
        except Exception:  # noqa: BLE001 - a timeout (10 s) is the figure
            failed += 1
            lat.append(10_000.0)
            if failed == 3 and len(lat) == 3:  # starved from the start: the rest would time out too
                break
    stop.set()
    return {"ms_median": statistics.median(lat), "ms_p99": float(np.percentile(lat, 99)), "ms_max": max(lat),
            "failed": failed, "tried": len(lat)}


def one_client(call: Callable[[], float], n: int) -> list[float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        model_ms = call()
        times.append((time.perf_counter() - t0) * 1000 - model_ms)
    return times


def concurrent(make_call: Callable[[], Callable[[], float]], clients: int, seconds: float) -> float:
    counts = [0] * clients
    stop = time.perf_counter() + seconds

    def run(i: int) -> None:
        call = make_call()
        while time.perf_counter() < stop:
            call()
            counts[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    return sum(counts) / seconds


def requests_floor(url: str, n: int) -> dict[str, float]:
    """``requests.get`` of ``/healthz``: what the requests client costs by itself (new connection each time)."""
    import requests

    def call() -> float:
        assert requests.get(f"{url}/healthz").status_code == 200
        return 0.0

    lat = one_client(call, n)
    return {"overhead_ms_median": statistics.median(lat), "overhead_ms_p90": float(np.percentile(lat, 90))}


def start_server(cmd: list[str], cwd: Path | None = None, env: dict[str, str] | None = None):  # noqa: ANN201
    """A server child process that prints 'serving ... on URL' (or just 'serving' for the peers) -> (proc, url)."""
    import os
    import subprocess

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=cwd,
                            env={**os.environ, **(env or {})})
    line = proc.stdout.readline()
    assert line.startswith("serving"), f"{cmd}: {line!r}"
    return proc, line.rsplit(" on ", 1)[1].strip() if " on " in line else ""


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=300)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--slow", type=int, default=32, help="slow senders (default 32: 2x the request threads)")
    p.add_argument("--slow-requests", type=int, default=40, help="round trips timed among the slow senders")
    p.add_argument("--fuzz", type=int, default=1000, help="malformed requests per fuzz round (0: skip)")
    p.add_argument("--fuzz-checkpoint", type=Path, metavar="DIR",
                   help="also fuzz `dexvla serve DIR` (a real checkpoint: torch and the model loaded), with its "
                        "malloc arena cap and without it (MALLOC_ARENA_MAX=64)")
    p.add_argument("--baseline", action="append", default=[], metavar="LABEL=DIR",
                   help="also serve with `dexvla serve` from another checkout DIR (e.g. a `git worktree` of an "
                        "older commit), labelled LABEL")
    p.add_argument("--out", type=Path)
    p.add_argument("--peer", type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.peer:
        flask_peer(a.peer)
        return
    import requests

    from dataclasses import asdict

    serve = [sys.executable, "-m", "dexvla", "serve", "--port", "0", "--scripted", json.dumps(asdict(SPEC))]
    root = Path(__file__).resolve().parents[1]
    procs, servers = {}, {}
    procs["dexvla"], servers["dexvla"] = start_server(serve, cwd=root)
    for spec in a.baseline:
        label, _, where = spec.partition("=")
        procs[label], servers[label] = start_server(serve, cwd=Path(where), env={"PYTHONPATH": where})
    peer_port = free_port()
    procs["Flask peer"], _ = start_server([sys.executable, __file__, "--peer", str(peer_port)])
    peer_url = f"http://127.0.0.1:{peer_port}"
    url = next(iter(servers.values()))
    info = PolicyClient(url).info()
    from dexvla.data.imagesize import ImageSize
    from dostwins.env import TwinEnv

    twin = TwinEnv("pick_cube", controller="ee_abs", views=("front",), image_size=ImageSize(height=224, width=224))
    frame = twin.reset(seed=0)["images"]["front"]
    frames = {"random pixels, PNG": (IMAGE, "png"), "twin camera frame, PNG": (frame, "png"),
              "twin camera frame, JPEG q95": (frame, "jpeg")}
    rows = {}
    rows["requests.get /healthz (client floor)"] = floor = requests_floor(url, a.requests)
    print(f"requests.get /healthz round trip (the requests client's own floor): median "
          f"{floor['overhead_ms_median']:.2f} ms (p90 {floor['overhead_ms_p90']:.2f})")
    for label, (image, fmt) in frames.items():
        png = encode_image(image, fmt)
        obs = Observation({"front": image}, STATE, "pick up the cube")

        def act_call(where: str):  # noqa: ANN202
            client = PolicyClient(where)
            client._info = info
            return lambda: client.act(obs)[1]["model_ms"]

        def frame_call(where: str):  # noqa: ANN202
            client = PolicyClient(where)

            def call() -> float:
                client.process_frame([], "pick up the cube", STATE, encoded=[png])
                return 0.0
            return call

        def requests_call(where: str):  # noqa: ANN202
            files = [("image", ("image_0.png", png, f"image/{fmt}"))]
            data = {"text": "pick up the cube", "states": json.dumps(STATE.tolist()), "episode_first_frame": "False"}

            def call() -> float:
                r = requests.post(f"{where}/process_frame", files=files, data=data)
                assert r.status_code == 200 and len(r.json()["response"]) == SPEC.horizon, r.text
                return 0.0
            return call

        print(f"-- 224x224 {label} ({len(png) / 1024:.0f} KiB)")
        cases = []
        for name, where in servers.items():
            cases += [(f"v1/act (msgpack, raw image), {name}", where, act_call),
                      (f"process_frame, {name}", where, frame_call),
                      (f"process_frame requests.post, {name}", where, requests_call)]
        cases += [("process_frame, Flask peer", peer_url, frame_call),
                  ("process_frame requests.post, Flask peer", peer_url, requests_call)]
        for name, where, make in cases:
            make(where)()  # warm up
            lat = one_client(make(where), a.requests)
            rps = concurrent(lambda: make(where), a.clients, a.seconds)
            row = rows[f"{label}: {name}"] = {"overhead_ms_median": statistics.median(lat),
                                              "overhead_ms_p90": float(np.percentile(lat, 90)), "rps_concurrent": rps}
            print(f"{name:52s} overhead median {row['overhead_ms_median']:.2f} ms (p90 {row['overhead_ms_p90']:.2f}), "
                  f"{a.clients} clients {rps:.0f} req/s", flush=True)
        for name in servers:
            for client in ("", " requests.post"):
                ours = rows[f"{label}: process_frame{client}, {name}"]
                peer = rows[f"{label}: process_frame{client}, Flask peer"]
                print(f"process_frame{client or ' (PolicyClient)'}, {name} vs Flask peer: overhead "
                      f"{peer['overhead_ms_median'] / ours['overhead_ms_median']:.2f}x lower, throughput "
                      f"{ours['rps_concurrent'] / peer['rps_concurrent']:.2f}x")
        print(f"goal <= 2 ms: v1/act {rows[f'{label}: v1/act (msgpack, raw image), dexvla']['overhead_ms_median']:.2f} "
              f"ms, process_frame {rows[f'{label}: process_frame, dexvla']['overhead_ms_median']:.2f} ms")
    everyone = {**servers, "Flask peer": peer_url}
    if a.slow:
        print(f"-- one client's /process_frame round trips among {a.slow} slow senders (one byte / 0.2 s each)")
        png = encode_image(IMAGE)
        for name, where in everyone.items():
            row = rows[f"slow senders: {name}"] = slow_senders(where, a.slow, a.slow_requests, png)
            print(f"{name:24s} median {row['ms_median']:.2f} ms, p99 {row['ms_p99']:.2f}, "
                  f"worst {row['ms_max']:.0f} ms, {row['failed']} of {row['tried']} failed (10 s timeout)", flush=True)
    if a.fuzz:
        corpus = fuzz_corpus(a.fuzz)
        print(f"-- RSS under malformed traffic: 2 rounds of {len(corpus)} malformed requests")
        if a.fuzz_checkpoint:
            ck = [sys.executable, "-m", "dexvla", "serve", "--port", "0", "--device", "cpu", str(a.fuzz_checkpoint)]
            procs["checkpoint, arenas capped"], everyone["checkpoint, arenas capped"] = start_server(ck, cwd=root)
            procs["checkpoint, MALLOC_ARENA_MAX=64"], everyone["checkpoint, MALLOC_ARENA_MAX=64"] = start_server(
                ck, cwd=root, env={"MALLOC_ARENA_MAX": "64"})
        for name, where in everyone.items():
            row = rows[f"fuzz memory: {name}"] = fuzz_memory(where, procs[name].pid, corpus)
            print(f"{name:24s} RSS {row['rss_mb_before']:.0f} -> {row['rss_mb_after_round_1']:.0f} -> "
                  f"{row['rss_mb_after_round_2']:.0f} MB; 5xx {row['5xx_round_1']}+{row['5xx_round_2']}, unanswered "
                  f"{row['unanswered_round_1']}+{row['unanswered_round_2']}, alive after: {row['alive']}", flush=True)
    if a.out:
        a.out.write_text(json.dumps(rows, indent=2))
    for proc in procs.values():
        proc.terminate()


if __name__ == "__main__":
    main()
