"""``dostwins eval openpi://HOST:PORT``: an openpi policy server evaluated in twins through the evaluator's own
machinery (a ``dexvla serve --openpi-upstream`` child in front of it). Against a dexvla checkpoint served with
``dexvla serve --protocol openpi`` (its metadata gives the keys, the dims and the sizes; the real openpi-client
gets the chunk the evaluator's client gets), against a bare openpi server of the test's own (no metadata: the
defaults, padded actions cut to the twin's dims), with declarations from the suite and the command line."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from typing import Iterator

import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from dexvla.data.imagesize import ImageSize
from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dostwins.cli import main as dostwins_main
from dostwins.eval.openpi_policy import OpenpiDeclaration, OpenpiSubmission, declare_openpi, upstream_spec
from dostwins.eval.results import read_records
from dostwins.eval.suites import SUITES, Suite, SuiteEntry, register_suite

from .test_eval import free_port

QUICK = ["--suite", "demo", "--episodes", "2", "--max-steps", "8", "--no-video"]


@pytest.fixture(scope="module")
def served(tiny_checkpoint) -> Iterator[tuple[str, str]]:
    """``dexvla serve CKPT --protocol openpi`` (the tiny checkpoint: cameras cam_high, cam_wrist at 32 px, 7 state
    and action dims): (its ws:// URL, its HTTP URL)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "dexvla", "serve", str(tiny_checkpoint), "--device", "cpu",
                             "--protocol", "openpi", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        http, ws = (proc.stdout.readline().rsplit(" on ", 1)[-1].strip() for _ in range(2))
        assert http.startswith("http://") and ws.startswith("ws://"), (http, ws)
        yield ws, http
    finally:
        proc.terminate()
        proc.wait(30)


def openpi(ws: str) -> str:
    return ws.replace("ws://", "openpi://")


def test_a_checkpoint_served_over_openpi_is_evaluated(served, tmp_path, monkeypatch):
    ws, http = served
    out = tmp_path / "ev"
    assert dostwins_main(["eval", "--policy", openpi(ws), *QUICK, "--out", str(out)]) == 0
    meta = json.loads((out / "eval.json").read_text())
    assert meta["submission"] == openpi(ws)
    # the server's cameras (cam_high, cam_wrist: not views of the twin) taken in order: front, wrist, at 32 px
    assert meta["twin"] == {"controller": "ee_abs", "views": ["front", "wrist"], "size": [32, 32], "render_mode": None}
    assert meta["policy"]["policy"] == "oft" and meta["policy"]["action_dim"] == 7
    recs = read_records(out)
    assert len(recs) == 2 and all(r["steps"] == 8 and r["infra_error"] is None for r in recs.values())
    assert all(r["failure"].startswith("horizon reached") for r in recs.values())
    # the same evaluation again: all recorded, nothing run, no server started or asked
    monkeypatch.setattr(OpenpiSubmission, "start", lambda self: pytest.fail("a finished evaluation started a server"))
    assert dostwins_main(["eval", openpi(ws), *QUICK, "--out", str(out)]) == 0
    assert len(read_records(out)) == 2


def test_the_evaluators_client_and_the_real_openpi_client_get_one_chunk(served, tmp_path):
    """A twin observation through the evaluator's path (HTTP -> the upstream child -> openpi) and through the real
    openpi-client: the same chunk, and the one the checkpoint's own /v1/act answers."""
    from dostwins.env import TwinEnv

    ws, http = served
    env = TwinEnv("pick_cube", robot="panda", views=("front", "wrist"), image_size=ImageSize(32, 32))
    obs = env.reset(seed=5)
    env.close()
    sub = OpenpiSubmission(openpi(ws), "demo", log_path=tmp_path / "server.log")
    try:
        bridge = PolicyClient(sub.ensure())
        assert bridge.info().cameras == ["front", "wrist"] and bridge.info().state_dim == 7
        chunk, _ = bridge.act(Observation(images=obs["images"], state=obs["state"], prompt=obs["prompt"]))
        bridge.close()
    finally:
        sub.stop()
    answer = WebsocketClientPolicy(ws).infer({"observation/image": obs["images"]["front"],
                                              "observation/wrist_image": obs["images"]["wrist"],
                                              "observation/state": obs["state"], "prompt": obs["prompt"]})
    np.testing.assert_array_equal(chunk.actions, answer["actions"])
    direct = PolicyClient(http)
    own, _ = direct.act(Observation(images={"cam_high": obs["images"]["front"], "cam_wrist": obs["images"]["wrist"]},
                                    state=obs["state"], prompt=obs["prompt"]))
    direct.close()
    np.testing.assert_array_equal(own.actions, answer["actions"])


@contextlib.contextmanager
def bare_openpi_server(dims: int = 32, horizon: int = 5, die_at: int = 0) -> Iterator[tuple[str, list[dict]]]:
    """An openpi server that is not dexvla's: empty metadata, chunks of ``dims`` padded dims that hold the state
    (the arm still, the gripper open); with ``die_at``, it goes away (stops listening, drops the connection) when
    that observation comes. Yields its ws:// URL and the observations it got."""
    seen: list[dict] = []

    def handler(conn) -> None:
        conn.send(msgpack_numpy.packb({}))
        with contextlib.suppress(ConnectionClosed):  # a client gone without a close frame (a killed process)
            for frame in conn:
                obs = msgpack_numpy.unpackb(frame)
                seen.append(obs)
                if len(seen) == die_at:
                    server.shutdown()
                    return
                actions = np.zeros((horizon, dims), np.float32)
                actions[:, :7] = obs["observation/state"][:7]
                actions[:, 6] = 1.0
                conn.send(msgpack_numpy.packb({"actions": actions, "server_timing": {"infer_ms": 0.0}}))

    with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            yield f"ws://127.0.0.1:{server.socket.getsockname()[1]}", seen
        finally:
            server.shutdown()
            thread.join(10)


def test_any_openpi_server_gets_the_defaults_and_the_command_lines_keys(tmp_path):
    with bare_openpi_server() as (ws, seen):
        out = tmp_path / "ev"
        assert dostwins_main(["eval", openpi(ws), *QUICK, "--out", str(out), "--openpi-map",
                              "observation/exterior_image_1_left=front", "--openpi-size", "48", "40"]) == 0
        meta = json.loads((out / "eval.json").read_text())
    info = meta["policy"]
    assert info["action_dim"] == 7 and info["gripper_dims"] == [6] and info["meaning"] == "absolute"
    assert info["horizon"] == 5  # learned from the answer to a blank observation
    assert info["policy"] == "openpi" and meta["twin"]["size"] == [48, 40] and meta["twin"]["controller"] == "ee_abs"
    assert json.loads(meta["submission"].split(" ", 1)[1])["keys"] == {"observation/exterior_image_1_left": "front"}
    assert len(seen) == 1 + 2 * 2  # the blank one, then 8 steps per episode, 5 actions per chunk
    keys = {"observation/exterior_image_1_left", "observation/wrist_image", "observation/state", "prompt"}
    assert set(seen[0]) == set(seen[1]) == keys
    first = seen[1]  # (seen[0]: the blank observation the upstream child learns the horizon from)
    assert first["observation/exterior_image_1_left"].shape == (40, 48, 3) and first["observation/state"].shape == (7,)
    assert "cube" in first["prompt"] and seen[0]["prompt"] == "" and not seen[0]["observation/wrist_image"].any()
    recs = read_records(out)
    assert all(r["steps"] == 8 and r["failure"].startswith("horizon reached") for r in recs.values()), recs


def test_an_openpi_server_gone_mid_evaluation_leaves_the_rest_not_run(tmp_path):
    """The episode it left fails (``server error``: the server is the submission's); the next ones find the
    upstream child unhealthy, cannot restart it (no metadata) and are left unscored, to run on resume."""
    from dostwins.cli import EXIT_NOT_RUN

    out = tmp_path / "ev"
    with bare_openpi_server(die_at=3) as (ws, seen):  # the blank observation, episode 0's first chunk, then gone
        code = dostwins_main(["eval", openpi(ws), *QUICK, "--episodes", "3", "--out", str(out)])
    assert code == EXIT_NOT_RUN and len(seen) == 3
    recs = sorted(read_records(out).values(), key=lambda r: r["seed"])
    assert recs[0]["failure"].startswith("server error: HTTP 500") and "openpi" in recs[0]["failure"]
    assert recs[0]["steps"] == 5 and recs[0]["infra_error"] is None
    for r in recs[1:]:
        assert r["failure"] is None and "no openpi policy server answers at ws://" in r["infra_error"], r


def suite(name: str, *robots: str) -> str:
    if name not in SUITES:
        register_suite(Suite(name, "openpi declaration test", tuple(SuiteEntry("pick_cube", r, episodes=1)
                                                                    for r in robots)))
    return name


def test_the_suites_declaration_then_the_command_line():
    meta = {"openpi_map": {"observation/image": "wrist", "observation/wrist_image": "front",
                           "observation/state": "state", "prompt": "prompt"},
            "camera_sizes": {"wrist": [24, 24], "front": [32, 32]}, "action_dim": 8, "meaning": "delta",
            "controller": "ee_delta", "gripper_dims": [6]}
    name = suite("openpi_declared", "panda")
    spec = upstream_spec("ws://h:1", meta, name, [])  # a dexvla server's metadata: its keys by view name
    assert spec["keys"] == meta["openpi_map"] and spec["cameras"] == ["wrist", "front"]
    assert spec["camera_sizes"] == {"wrist": [24, 24], "front": [24, 24]} and spec["action_dim"] == 8
    assert spec["controller"] == "ee_abs" and spec["meaning"] == "delta"  # delta chunks run on the absolute form
    declare_openpi(name, "panda", OpenpiDeclaration(keys={"observation/top": "front"}, action_dim=7,
                                                    meaning="absolute", controller="joint"))
    cli = OpenpiDeclaration(keys={"observation/joints": "state"}, gripper_dims=(), size=ImageSize(16, 20))
    sub = OpenpiSubmission("openpi://h:1", name, cli)
    spec = upstream_spec("ws://h:1", meta, name, sub.layers)
    assert spec["keys"] == {"observation/image": "wrist", "prompt": "prompt", "observation/top": "front",
                            "observation/joints": "state"}
    assert spec["action_dim"] == 7 and spec["meaning"] == "absolute" and spec["controller"] == "joint"
    assert spec["gripper_dims"] == [] and spec["state_dim"] == 8  # panda's 7 joints and its gripper
    assert spec["camera_sizes"]["front"] == [16, 20]
    said = '{"gripper_dims": [], "keys": {"observation/joints": "state"}, "size": [20, 16]}'
    assert sub.identity == f"openpi://h:1 {said}"
    two = suite("openpi_two_robots", "panda", "ur5e")
    declare_openpi(two, "panda", OpenpiDeclaration(action_dim=7))
    declare_openpi(two, "ur5e", OpenpiDeclaration(action_dim=8))
    with pytest.raises(ValueError, match="declares its robots' openpi mappings differently"):
        OpenpiSubmission("openpi://h:1", two)


def test_command_line_errors(tmp_path, capsys):
    out = str(tmp_path / "ev")
    cases = [(["eval", "http://127.0.0.1:1", "--openpi-map", "a=front"], "go with an openpi:// submission"),
             (["eval", "openpi://127.0.0.1", "--suite", "demo"], "openpi://HOST:PORT expected"),
             (["eval", "--policy", f"openpi://127.0.0.1:{free_port()}"], "no openpi policy server answers at ws://"),
             (["eval", "x", "--policy", "openpi://h:1"], "--policy is the submission")]
    for argv, message in cases:
        assert dostwins_main([*argv, "--out", out]) == 2
        assert message in capsys.readouterr().err
    with bare_openpi_server() as (ws, _seen):
        assert dostwins_main(["eval", openpi(ws), *QUICK, "--out", out, "--openpi-map", "observation/image=nope"]) == 2
        assert "no view 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()
