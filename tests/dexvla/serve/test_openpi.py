"""The openpi websocket protocol, served (``dexvla serve --protocol openpi``) and called (``--openpi-upstream``),
checked with the real ``openpi-client`` package: its ``WebsocketClientPolicy`` reads the metadata and gets the chunk
``/v1/act`` gives for the same observation, its ``ActionChunkBroker`` drives a twin episode; bad frames get a text
message and close 1011 while the server serves on; decoding builds numeric arrays only."""

from __future__ import annotations

import contextlib
import json
import pickle
import subprocess
import sys
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient, ServerError
from dexvla.serve.openpi import OpenpiError, OpenpiServer, OpenpiUpstream, UpstreamSpec, resolve_keys, unpackb
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, Servable, ServeConfig

from ...checkpoints import copy_checkpoint, edit_json

SPEC = ScriptedSpec(state_dim=7, horizon=4, gripper_dims=[6], cameras=["front", "wrist"], camera_size=[32, 32])


@contextlib.contextmanager
def serving(policy: Servable, declared: dict | None = None, **config) -> Iterator[tuple[PolicyServer, OpenpiServer]]:
    """The HTTP routes and the openpi websocket in front of one app, as ``dexvla serve --protocol openpi`` runs them
    (free ports on 127.0.0.1)."""
    server = PolicyServer(policy, ServeConfig(port=0, **config)).start()
    token = config.get("token", "")
    ws = OpenpiServer(server.app, resolve_keys(server.info, declared), port=0, token=token).start()
    ws.show_in_info()
    try:
        yield server, ws
    finally:
        ws.stop()
        server.shutdown()


def observation(seed: int = 0, size: int = 32) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.normal(size=7).astype(np.float32), "prompt": "pick up the red cube"}


@pytest.fixture(scope="module")
def tiny_policy(tiny_checkpoint):
    import torch

    from dexvla.policies.runtime import Policy

    torch.set_num_threads(1)
    return Policy.from_checkpoint(tiny_checkpoint, device="cpu")


def test_websocket_client_policy_gets_the_chunk_v1_act_gives(tiny_policy):
    with serving(tiny_policy) as (server, ws):
        client = WebsocketClientPolicy(ws.url)
        meta = client.get_server_metadata()
        info = server.info
        assert meta["server"] == "dexvla" and meta["action_dim"] == info.action_dim == 7
        assert meta["cameras"] == ["cam_high", "cam_wrist"] and meta["horizon"] == info.horizon
        assert meta["openpi_map"] == {"observation/image": "cam_high", "observation/wrist_image": "cam_wrist",
                                      "observation/state": "state", "prompt": "prompt"}
        http = PolicyClient(server.url)
        assert http.info().cameras == info.cameras
        for seed in (0, 1):
            obs = observation(seed)
            answer = client.infer(obs)
            chunk, _ = http.act(Observation(images={"cam_high": obs["observation/image"],
                                                    "cam_wrist": obs["observation/wrist_image"]},
                                            state=obs["observation/state"], prompt=obs["prompt"]))
            assert answer["actions"].dtype == np.float32 and answer["actions"].shape == (info.horizon, 7)
            np.testing.assert_array_equal(answer["actions"], chunk.actions)
            assert set(answer["server_timing"]) >= {"infer_ms"} and answer["policy_timing"]["batch"] == 1
        assert "prev_total_ms" in answer["server_timing"]  # from the second answer on, as openpi's server does
        with urllib.request.urlopen(server.url + "/v1/info") as r:
            shown = json.loads(r.read())["openpi"]
        assert shown == {"url": ws.url, "observation": meta["openpi_map"]}
        with urllib.request.urlopen(ws.url.replace("ws://", "http://") + "/healthz") as r:
            assert r.status == 200 and r.read() == b"OK\n"
        http.close()


def test_action_chunk_broker_drives_a_twin_episode(tiny_policy):
    from dexvla.data.imagesize import ImageSize
    from dostwins.env import TwinEnv

    env = TwinEnv("pick_cube", robot="panda", controller="ee_abs", views=("front", "wrist"),
                  image_size=ImageSize(32, 32))
    with serving(tiny_policy) as (server, ws):
        horizon = server.info.horizon
        broker = ActionChunkBroker(WebsocketClientPolicy(ws.url), action_horizon=horizon)
        obs = env.reset(seed=3)
        chunks, steps = [], 6 * horizon
        for t in range(steps):
            msg = {"observation/image": obs["images"]["front"], "observation/wrist_image": obs["images"]["wrist"],
                   "observation/state": obs["state"], "prompt": obs["prompt"]}
            if t % horizon == 0:  # what the broker asks for now: the chunk of this observation
                chunks.append(WebsocketClientPolicy(ws.url).infer(msg)["actions"])
            action = broker.infer(msg)["actions"]
            assert action.shape == (7,) and np.isfinite(action).all()
            np.testing.assert_array_equal(action, chunks[-1][t % horizon])
            obs, _, done, truncated, _ = env.step(action)
            assert not truncated
        assert server.queue.batches == 2 * steps // horizon  # the broker asked once per chunk (and so did the check)
    env.close()


def test_each_connection_is_a_session_and_connections_share_the_batching():
    stateful = ScriptedSpec(**{**vars(SPEC), "stateful": True, "rate": 1.0})
    with serving(ScriptedPolicy(stateful)) as (_server, ws):
        a, b = WebsocketClientPolicy(ws.url), WebsocketClientPolicy(ws.url)
        obs = {**observation(), "observation/state": np.zeros(7, np.float32)}
        step = lambda client: int(client.infer(obs)["actions"][0, 0]) - 1  # noqa: E731 - the session's step count
        assert [step(a), step(a), step(b), step(a), step(b)] == [0, 1, 0, 2, 1]
        assert step(WebsocketClientPolicy(ws.url)) == 0  # a new connection starts a new episode
    slow = ScriptedSpec(**{**vars(SPEC), "latency_s": 0.05})
    with serving(ScriptedPolicy(slow), max_batch=4, batch_wait_ms=200) as (server, ws):
        clients = [WebsocketClientPolicy(ws.url) for _ in range(4)]
        with ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(lambda c: c.infer(observation()), clients))
        assert max(a["policy_timing"]["batch"] for a in answers) > 1 and server.queue.batches < 4


def refused(url: str, frame: bytes | str) -> tuple[str, int]:
    """Send one frame after the metadata: the server's text answer and the close code."""
    with connect(url, compression=None, proxy=None) as conn:
        unpackb(conn.recv())
        conn.send(frame)
        text = conn.recv(timeout=10)
        with pytest.raises(Exception):
            conn.recv(timeout=10)
        return text, conn.close_code


def ndarray(dtype: str, shape: list[int], data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def test_bad_frames_get_a_message_then_1011_and_the_server_serves_on():
    with serving(ScriptedPolicy(SPEC)) as (server, ws):
        good = observation()
        bad = {
            "not msgpack": (b"\xc1\xc1 surely not", "not msgpack"),
            "a text frame": ("hello", "text frame"),
            "missing key": (msgpack_numpy.packb({k: v for k, v in good.items() if k != "prompt"}),
                            "lacks key(s) 'prompt'"),
            "wrong shape": (msgpack_numpy.packb({**good, "observation/image": np.zeros((32, 32), np.uint8)}),
                            "'observation/image' (camera 'front'): shape [32, 32]"),
            "float pixels": (msgpack_numpy.packb({**good, "observation/wrist_image": np.zeros((8, 8, 3))}),
                             "uint8 pixels expected"),
            "state length": (msgpack_numpy.packb({**good, "observation/state": np.zeros(5, np.float32)}),
                             "has 5 values, the policy takes 7"),
            "object dtype": (msgpack.packb({**{k: v for k, v in good.items() if k == "prompt"},
                                            "observation/image": ndarray("|O", [1], pickle.dumps(print))}),
                             "only bool, integer and float arrays"),
            "short data": (msgpack.packb({"observation/image": ndarray("|u1", [32, 32, 3], b"\0" * 10)}),
                           "needs 3072 bytes, the frame holds 10"),
            "not a map": (msgpack.packb([1, 2, 3]), "a map of openpi keys"),
        }
        for what, (frame, message) in bad.items():
            text, code = refused(ws.url, frame)
            assert message in text and code == 1011, (what, text, code)
        client = WebsocketClientPolicy(ws.url)  # still serving, over openpi and HTTP
        assert client.infer(good)["actions"].shape == (4, 7)
        with pytest.raises(RuntimeError, match="lacks key"):
            client.infer({"prompt": "x"})
        assert PolicyClient(server.url).health()


def test_decoding_builds_numeric_arrays_only():
    for dtype in ("<f4", "|u1", "|b1", "<i8", ">f8"):
        a = np.arange(6).astype(dtype).reshape(2, 3)
        np.testing.assert_array_equal(unpackb(msgpack_numpy.packb({"a": a}))["a"], a)
    for dtype in ("|O", "|V8", "<U2", "<c8", "f4,f4", "(2,)f4", "<M8[s]"):  # the data fits: the dtype is refused
        with pytest.raises(OpenpiError, match="only bool, integer and float arrays"):
            unpackb(msgpack.packb(ndarray(dtype, [1], b"\0" * np.dtype(dtype).itemsize)))
    for dtype in ("x", 5, "<f4" * 4):
        with pytest.raises(OpenpiError, match="not a numpy dtype|a numpy dtype string"):
            unpackb(msgpack.packb(ndarray(dtype, [1], b"\0" * 4)))
    with pytest.raises(OpenpiError, match="not msgpack"):
        unpackb(pickle.dumps({"a": 1}))  # a pickle is not msgpack; nothing unpickles it
    with pytest.raises(OpenpiError, match="shape"):
        unpackb(msgpack.packb(ndarray("<f4", [-1], b"")))
    assert unpackb(msgpack_numpy.packb(np.float32(1.5))) == np.float32(1.5)


def test_the_token_guards_the_handshake_not_the_health_route():
    with serving(ScriptedPolicy(SPEC), token="s3cret") as (_server, ws):
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketClientPolicy(ws.url)
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketClientPolicy(ws.url, api_key="wrong")
        assert WebsocketClientPolicy(ws.url, api_key="s3cret").infer(observation())["actions"].shape == (4, 7)
        with urllib.request.urlopen(ws.url.replace("ws://", "http://") + "/healthz") as r:
            assert r.status == 200


def test_an_openpi_server_served_over_http_through_the_upstream():
    """``--openpi-upstream``: dexvla's HTTP routes in front of an openpi server give its chunks, cut to action_dim;
    its error message reaches the HTTP client as a 500 and the next request reconnects."""
    with serving(ScriptedPolicy(SPEC)) as (direct, ws):
        spec = UpstreamSpec(url=ws.url, keys={"observation/image": "top", "observation/wrist_image": "hand",
                                              "observation/state": "state", "prompt": "prompt"},
                            cameras=["top", "hand"], camera_sizes={"top": [32, 32], "hand": [32, 32]}, state_dim=7,
                            action_dim=6, gripper_dims=[5], controller="ee_abs")
        upstream = OpenpiUpstream(spec)
        assert upstream.metadata["server"] == "dexvla"
        with PolicyServer(upstream, ServeConfig(port=0)) as bridge:
            client = PolicyClient(bridge.url)
            info = client.info()
            assert info.cameras == ["top", "hand"] and info.action_dim == 6 and info.controller == "ee_abs"
            obs = observation(2)
            images = {"top": obs["observation/image"], "hand": obs["observation/wrist_image"]}
            chunk, _ = client.act(Observation(images=images, state=obs["observation/state"], prompt=obs["prompt"]))
            want = WebsocketClientPolicy(ws.url).infer(obs)["actions"]
            np.testing.assert_array_equal(chunk.actions, want[:, :6])
            assert chunk.gripper_dims == [5]
            keys = upstream.spec.keys
            upstream.spec.keys = {k: v for k, v in keys.items() if v != "prompt"}  # the openpi server refuses it
            with pytest.raises(ServerError, match="HTTP 500: .*answered an error: .*lacks key.*'prompt'"):
                client.act(Observation(images=images, state=obs["observation/state"], prompt="x"))
            upstream.spec.keys = keys
            again, _ = client.act(Observation(images=images, state=obs["observation/state"], prompt=obs["prompt"]))
            np.testing.assert_array_equal(again.actions, chunk.actions)
            client.close()
    with pytest.raises(ConnectionError, match="no openpi policy server"):
        OpenpiUpstream(spec)  # nothing listens there now


def serve_lines(*args: str) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "dexvla", "serve", "--port", "0", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines = [proc.stdout.readline(), proc.stdout.readline()]
    return proc, lines


def test_the_mapping_is_the_checkpoints_then_the_command_lines(tiny_checkpoint, tmp_path):
    """``dexvla serve --protocol openpi``: the checkpoint's inference.openpi_map over the defaults, --openpi-map over
    both, in the metadata and /v1/info; the two serving lines; a mapping that does not fit is exit 2."""
    ckpt = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    edit_json(ckpt, "exp.json", lambda d: d["config"]["inference"].update(
        openpi_map={"observation/exterior_image_1_left": "cam_high"}))
    proc, lines = serve_lines(str(ckpt), "--mean-action", "--protocol", "openpi", "--openpi-map",
                              "observation/joint_position=state")
    try:
        assert lines[0].startswith("serving mean_action") and " on http://127.0.0.1:" in lines[0], lines
        assert lines[1].startswith("serving mean_action") and " over openpi on ws://127.0.0.1:" in lines[1], lines
        ws_url, http_url = lines[1].rsplit(" on ", 1)[1].strip(), lines[0].rsplit(" on ", 1)[1].strip()
        want = {"observation/wrist_image": "cam_wrist", "prompt": "prompt",
                "observation/exterior_image_1_left": "cam_high", "observation/joint_position": "state"}
        assert WebsocketClientPolicy(ws_url).get_server_metadata()["openpi_map"] == want
        with urllib.request.urlopen(http_url + "/v1/info") as r:
            assert json.loads(r.read())["openpi"]["observation"] == want
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    for bad, message in ((["--openpi-map", "observation/image=nope"], "'nope': not a camera of the policy"),
                         (["--openpi-map", "observation/image"], "KEY=TARGET expected"),
                         (["--openpi-map", "observation/other=cam_wrist", "--openpi-map", "extra=cam_wrist"],
                          "both carry 'cam_wrist'")):
        r = subprocess.run([sys.executable, "-m", "dexvla", "serve", str(ckpt), "--mean-action", "--port", "0",
                            "--protocol", "openpi", *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and message in r.stderr and r.stderr.startswith("error: "), r.stderr
    r = subprocess.run([sys.executable, "-m", "dexvla", "serve", str(ckpt), "--mean-action", "--openpi-map", "a=b"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "go with --protocol openpi" in r.stderr


def test_a_taken_port_is_a_one_line_error():
    with serving(ScriptedPolicy(SPEC)) as (_server, ws):
        r = subprocess.run([sys.executable, "-m", "dexvla", "serve", "--scripted", "{}", "--protocol", "openpi",
                            "--port", str(ws.port), "--http-port", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(f"error: cannot bind 127.0.0.1:{ws.port}"), r.stderr
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(ws.url.replace("ws://", "http://") + "/healthz", timeout=2)
