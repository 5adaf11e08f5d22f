"""Inference-service overhead on loopback (issue #5), with a ratio against a Flask server of the kind Dexbotic
runs (its ``/process_frame`` handled by Flask's threaded development server, same image decoding).

    python bench/serve_overhead.py [--requests 300] [--clients 16] [--seconds 5] [--waitress]
                                   [--baseline LABEL=DIR ...]

The policy is the scripted one (its model time, ~0.01 ms, is subtracted), so what is measured is the service:
HTTP, multipart or msgpack parsing, PNG decoding of one 224x224 image (random pixels: the largest PNG),
validation, the inference queue, and the answer. Every server runs in a process of its own: ``dexvla serve
--scripted`` (cheroot), the Flask peer (this file with ``--peer PORT``), with ``--waitress`` the same
``PolicyApp`` on waitress (this file with ``--waitress-peer PORT``; waitress is not a dependency, install it to
compare), and with ``--baseline LABEL=DIR`` ``dexvla serve`` from another checkout (e.g. ``git worktree add
/tmp/old COMMIT``), to compare with an older server in the same run. Clients build their requests once
(client-side PNG encoding is not the service's). Reports the median round trip minus model time for one client,
and requests/s with N concurrent clients. Two clients send ``/process_frame``:

- ``PolicyClient`` (dexvla's own, ``http.client``): one HTTP/1.1 connection per client, kept alive while the
  server allows it (ours does; werkzeug's development server, the peer's, closes every connection), the same
  multipart body as ``requests`` builds. Its own cost is small, so its figure is the service overhead.
- ``requests.post(files=..., data=...)``, exactly what Dexbotic's clients call: a new connection per request
  and the library's own per-request work. ``requests.get /healthz`` (which costs the server almost nothing)
  is printed as that client's floor.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexvla.policies.types import Observation  # noqa: E402
from dexvla.serve.client import PolicyClient  # noqa: E402
from dexvla.serve.protocol import decode_image, encode_image, Limits  # noqa: E402
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec  # noqa: E402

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


def waitress_peer(port: int) -> None:
    """dexvla's own WSGI application (:class:`~dexvla.serve.server.PolicyApp`) on waitress instead of cheroot."""
    from waitress.server import create_server

    from dexvla.serve.server import PolicyApp, ServeConfig

    cfg = ServeConfig(port=port)
    server = create_server(PolicyApp(ScriptedPolicy(SPEC), cfg), host="127.0.0.1", port=port, threads=cfg.threads,
                           connection_limit=cfg.max_connections, channel_timeout=int(cfg.idle_timeout_s),
                           max_request_body_size=cfg.limits.max_request_bytes, recv_bytes=256 * 1024,
                           asyncore_use_poll=True)
    print("serving", flush=True)
    server.run()


def one_client(call, n: int) -> list[float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        model_ms = call()
        times.append((time.perf_counter() - t0) * 1000 - model_ms)
    return times


def concurrent(make_call, clients: int, seconds: float) -> float:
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
    p.add_argument("--waitress", action="store_true", help="also the same WSGI app on waitress (if installed)")
    p.add_argument("--baseline", action="append", default=[], metavar="LABEL=DIR",
                   help="also serve with `dexvla serve` from another checkout DIR (e.g. a `git worktree` of an "
                        "older commit), labelled LABEL")
    p.add_argument("--out", type=Path)
    p.add_argument("--peer", type=int, help=argparse.SUPPRESS)
    p.add_argument("--waitress-peer", type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.peer:
        flask_peer(a.peer)
        return
    if a.waitress_peer:
        waitress_peer(a.waitress_peer)
        return
    import requests

    from dataclasses import asdict

    serve = [sys.executable, "-m", "dexvla", "serve", "--port", "0", "--scripted", json.dumps(asdict(SPEC))]
    root = Path(__file__).resolve().parents[1]
    procs, servers = [], {}
    proc, servers["dexvla"] = start_server(serve, cwd=root)
    procs.append(proc)
    if a.waitress:
        port = free_port()
        proc, _ = start_server([sys.executable, __file__, "--waitress-peer", str(port)])
        procs.append(proc)
        servers["dexvla app on waitress"] = f"http://127.0.0.1:{port}"
    for spec in a.baseline:
        label, _, where = spec.partition("=")
        proc, servers[label] = start_server(serve, cwd=Path(where), env={"PYTHONPATH": where})
        procs.append(proc)
    peer_port = free_port()
    proc, _ = start_server([sys.executable, __file__, "--peer", str(peer_port)])
    procs.append(proc)
    peer_url = f"http://127.0.0.1:{peer_port}"
    url = next(iter(servers.values()))
    info = PolicyClient(url).info()
    from dostwins.env import TwinEnv

    twin = TwinEnv("pick_cube", controller="ee_abs", views=("front",), image_size=(224, 224))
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
    if a.out:
        a.out.write_text(json.dumps(rows, indent=2))
    for proc in procs:
        proc.terminate()


if __name__ == "__main__":
    main()
