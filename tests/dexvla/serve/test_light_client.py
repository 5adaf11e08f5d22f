"""The light client (packages/dexvla-client, import package ``dexvla_client``): it loads nothing heavy, dexvla's
clients and policy types are its classes (one implementation), and, installed into a fresh venv that holds neither
dexvla nor torch, it drives served policies (a scripted one, and a real checkpoint under ``dexvla serve``) to the
same chunks and actions as dexvla's own client."""

from __future__ import annotations

import re
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from dexvla.serve.scripted import ScriptedSpec

from .conftest import running

REPO = Path(__file__).resolve().parents[3]
PACKAGE = REPO / "packages" / "dexvla-client"
# what a benchmark's environment must not be made to install (or load) for the client
HEAVY = ("torch", "transformers", "mujoco", "av", "cv2", "PIL", "dexvla", "dostwins")

# Runs in the fresh venv (numpy, msgpack, dexvla_client only) as a script, and in this process with dexvla's
# classes handed to drive(): both sides make the same requests and report what they got.
DRIVER = r'''
import importlib.util, json, sys
import numpy as np

def drive(url, DexClient, PolicyClient, Observation, schemes, steps):
    client = PolicyClient(url)
    info = client.info()
    rng = np.random.default_rng(7)
    h, w = info.image_size
    images = {cam: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for cam in info.cameras}
    state = (0.1 * np.arange(1, info.state_dim + 1) / info.state_dim).astype(np.float32)
    obs = Observation(images, state, "pick up the cube")
    chunk, _ = client.act(obs, reset=True)
    as_json, _ = PolicyClient(url, fmt="json").act(obs, reset=True)
    framed = client.process_frame([images[c] for c in info.cameras], "pick up the cube", state, first=True)
    out = {"health": client.health(), "info": vars(info), "act": chunk.actions.tolist(), "meaning": chunk.meaning,
           "gripper_dims": chunk.gripper_dims, "act_json": as_json.actions.tolist(), "process_frame": framed.tolist(),
           "rollouts": {}}
    for scheme, kwargs in schemes:
        dex = DexClient(client, scheme, **kwargs)
        dex.reset()
        s, actions = state.copy(), []
        for t in range(steps):
            a = dex.act({"images": images, "state": s, "prompt": "pick up the cube"})
            actions.append(np.asarray(a, np.float32).tolist())
            n = min(len(s), len(a))  # a robot that tracks the action with a small deterministic error
            s = s.copy()
            s[:n] = np.asarray(a[:n], np.float32) + np.float32(0.004 * np.sin(3 * t + 1))
        out["rollouts"][scheme] = {"scheme": dex.scheme, "actions": actions}
    client.close()
    return out

if __name__ == "__main__":
    import dexvla_client
    from dexvla_client import DexClient, Observation, PolicyClient
    url, schemes, steps = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
    out = drive(url, DexClient, PolicyClient, Observation, schemes, steps)
    out["env"] = {"version": dexvla_client.__version__, "file": dexvla_client.__file__,
                  "loaded": sorted(m for m in json.loads(sys.argv[4]) if m in sys.modules),
                  "installed": sorted(m for m in json.loads(sys.argv[4]) if importlib.util.find_spec(m))}
    print(json.dumps(out))
'''

SCHEME_RUNS = [("sync", {"replan": 3}), ("temporal", {"decay": 0.5}), ("adaptive", {"alpha": 5.0}),
               ("async_blend", {"execute": 2, "delay": 1})]


def clean_env() -> dict[str, str]:
    """This process's environment without what would let another interpreter find this checkout's packages."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}


# ---------------------------------------------------------------------------------------------- fast
def test_importing_the_light_client_loads_nothing_but_numpy_and_msgpack(tmp_path):
    """A fresh interpreter of the project's venv: importing every module of the light client loads none of the heavy
    packages, and no third-party module besides numpy and msgpack (what the interpreter had loaded at start
    excepted: the venv's .pth hooks)."""
    code = ("import json, sys\nbefore = set(sys.modules)\n"
            "import dexvla_client, dexvla_client.actions, dexvla_client.client, dexvla_client.schemes, "
            "dexvla_client.types, dexvla_client.wire\n"
            "new = {m.split('.')[0] for m in set(sys.modules) - before}\n"
            f"print(json.dumps({{'heavy': sorted(m for m in {HEAVY!r} if m in sys.modules), "
            "'third_party': sorted(m for m in new - set(sys.stdlib_module_names) if not m.startswith('_'))}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path,
                       env=clean_env())
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["heavy"] == [], got
    # cython_runtime: the module Cython-compiled extensions (numpy's, msgpack's) register, not a package
    assert set(got["third_party"]) <= {"dexvla_client", "numpy", "msgpack", "cython_runtime"}, got
    assert "dexvla_client" in got["third_party"]


def test_dexvla_uses_the_light_clients_classes_and_functions():
    """One implementation: dexvla's client, policy types, wire names and delta maths are the light client's."""
    import dexvla_client
    import dexvla_client.actions
    import dexvla_client.wire

    from dexvla import config
    from dexvla.data import transforms
    from dexvla.data.errors import DexdataError
    from dexvla.policies import types
    from dexvla.serve import client, protocol

    for name in ("DexClient", "PolicyClient", "ServerError", "SCHEMES", "SCHEME_ALIASES"):
        assert getattr(client, name) is getattr(dexvla_client, name), name
    assert client.multipart is dexvla_client.wire.multipart and client.absolute is dexvla_client.absolute
    for name in ("Observation", "ActionChunk", "PolicyInfo", "ACTION_MEANINGS"):
        assert getattr(types, name) is getattr(dexvla_client, name), name
    for name in ("JSON", "MSGPACK", "MSGPACK_TYPES", "raw_image"):
        assert getattr(protocol, name) is getattr(dexvla_client.wire, name), name
    # the action words of the config and the data layer are the light client's
    from dexvla.data import meaning

    assert config.ACTION_MODES is dexvla_client.ACTION_MODES
    assert meaning.ACTION_MEANINGS is dexvla_client.ACTION_MEANINGS
    # the data layer's to_delta / from_delta are the light client's maths, with the data layer's error
    rng = np.random.default_rng(0)
    a, s = rng.normal(size=(2, 5, 4)).astype(np.float32), rng.normal(size=(2, 4)).astype(np.float32)
    for mode in ("delta", "relative"):
        d = transforms.to_delta(a, s, mode, [3], [2])
        np.testing.assert_array_equal(d, dexvla_client.to_delta(a, s, mode, [3], [2]))
        np.testing.assert_array_equal(transforms.from_delta(d, s, mode, [3], [2]),
                                      dexvla_client.from_delta(d, s, mode, [3], [2]))
    with pytest.raises(DexdataError, match="actions: delta actions need a state with >= 4 dims, got 3"):
        transforms.from_delta(a, s[:, :3], "delta")
    with pytest.raises(dexvla_client.actions.StateDimsError):
        dexvla_client.from_delta(a, s[:, :3], "delta")


def test_no_module_of_dexvla_defines_a_client_or_a_contract_type_again():
    """By the source: no class of these names and no scheme maths anywhere in dexvla (a second implementation would
    drift from the light client's)."""
    names = {"DexClient", "PolicyClient", "ServerError", "Observation", "ActionChunk", "PolicyInfo"}
    functions = {"raw_image", "check_actions", "multipart", "absolute", "_blend", "_observation", "_wrap",
                 "_delta_dims", "_chunk_and_state"}
    found = []
    defined = re.compile(r"^\s*(class|def)\s+(\w+)", re.M)  # by the text: CPython 3.11.7's ast.parse can raise
    for path in sorted((REPO / "dexvla").rglob("*.py")):    # SystemError deep in a long test run
        text = path.read_text()
        for m in defined.finditer(text):
            kind, name = m.groups()
            if kind == "class" and name in names or kind == "def" and name in functions:
                found.append(f"{path.relative_to(REPO)}:{text.count(chr(10), 0, m.start()) + 1} {name}")
    assert found == []


def test_png_files_decode_to_the_image_on_the_server():
    from dexvla_client.wire import encode_png

    from dexvla.serve.protocol import Limits, decode_image

    for shape in [(1, 1, 3), (5, 7, 3), (64, 48, 3), (9, 4)]:
        im = np.random.default_rng(len(shape)).integers(0, 256, shape, dtype=np.uint8)
        back = decode_image(encode_png(im), "image", Limits())
        np.testing.assert_array_equal(back, im if im.ndim == 3 else np.repeat(im[:, :, None], 3, axis=2))
    smooth = np.tile(np.arange(64, dtype=np.uint8)[:, None, None], (1, 64, 3))
    assert len(encode_png(smooth)) < smooth.size // 10  # the Up filter makes smooth images small
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2, 3), np.float32))


def test_the_client_side_blend_has_its_own_name_and_rtc_needs_a_policy_that_inpaints():
    from dexvla_client import SCHEMES, DexClient

    assert SCHEMES == ("sync", "temporal", "adaptive", "async_blend", "rtc")
    spec = ScriptedSpec(state_dim=3, horizon=8, rate=0.01, gripper_dims=[2], cameras=["front"], latency_s=0.01)
    with running(spec) as server:
        assert DexClient(server.url, "async_blend", execute=3, delay=2).scheme == "async_blend"
        with pytest.raises(ValueError, match=r"does not do real-time chunking .* use the async_blend scheme"):
            DexClient(server.url, "rtc", execute=3, delay=2)
        with pytest.raises(ValueError, match="async_blend needs execute"):
            DexClient(server.url, "async_blend", execute=7, delay=2)


# ---------------------------------------------------------------------------------------------- a fresh venv
@pytest.fixture(scope="module")
def light_venv(tmp_path_factory) -> Path:
    """A fresh venv with the light client installed the way a benchmark installs it (``pip install
    packages/dexvla-client``, from a copy, so the build leaves nothing in the checkout): its python. About 10 s with
    pip's cache warm (numpy, msgpack and setuptools fetched from the index otherwise)."""
    root = tmp_path_factory.mktemp("light_venv")
    src = root / "dexvla-client"
    shutil.copytree(PACKAGE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120, env=clean_env())
    python = venv / "bin" / "python"
    r = subprocess.run([str(python), "-m", "pip", "install", "-q", str(src)], capture_output=True, text=True,
                       timeout=600, env=clean_env(), cwd=root)
    assert r.returncode == 0, r.stderr[-3000:]
    return python


def drive_from_venv(python: Path, url: str, steps: int, cwd: Path) -> dict[str, Any]:
    script = cwd / "drive.py"
    script.write_text(DRIVER)
    r = subprocess.run([str(python), str(script), url, json.dumps(SCHEME_RUNS), str(steps), json.dumps(HEAVY)],
                       capture_output=True, text=True, timeout=300, cwd=cwd, env=clean_env())
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.splitlines()[-1])


def drive_with_dexvla(url: str, steps: int) -> dict[str, Any]:
    from dexvla.policies.types import Observation
    from dexvla.serve.client import DexClient, PolicyClient

    namespace: dict[str, Any] = {"__name__": "driver"}
    exec(compile(DRIVER, "driver", "exec"), namespace)
    return json.loads(json.dumps(namespace["drive"](url, DexClient, PolicyClient, Observation, SCHEME_RUNS, steps)))


def assert_same_answers(light: dict[str, Any], own: dict[str, Any], venv_python: Path) -> None:
    env = light.pop("env")
    version = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]["version"]
    assert env["version"] == version and Path(env["file"]).is_relative_to(venv_python.parents[1]), env
    assert env["loaded"] == [] and env["installed"] == [], env  # no heavy package there, not even installed
    assert light["health"] is True and light["info"] == own["info"]
    for key in ("act", "act_json", "process_frame"):
        np.testing.assert_array_equal(np.asarray(light[key], np.float32), np.asarray(own[key], np.float32), key)
    assert (light["meaning"], light["gripper_dims"]) == (own["meaning"], own["gripper_dims"])
    assert light["rollouts"].keys() == own["rollouts"].keys() == {s for s, _ in SCHEME_RUNS}
    for scheme, run in own["rollouts"].items():
        assert light["rollouts"][scheme]["scheme"] == run["scheme"]
        np.testing.assert_array_equal(np.asarray(light["rollouts"][scheme]["actions"], np.float32),
                                      np.asarray(run["actions"], np.float32), scheme)


@pytest.mark.slow  # 10-25 s on this box (the venv and pip), and pip may need the index
def test_a_fresh_venv_drives_a_scripted_server_like_dexvlas_client(light_venv, tmp_path):
    """Delta chunks (integrated by the client), a gripper dim, every scheme; the server a real PolicyServer."""
    spec = ScriptedSpec(state_dim=4, horizon=6, rate=0.02, meaning="delta", gripper_dims=[3], gripper=0.6,
                        cameras=["front", "wrist"], image_size=16, latency_s=0.005)
    with running(spec) as server:
        light = drive_from_venv(light_venv, server.url, 10, tmp_path)
        own = drive_with_dexvla(server.url, 10)
    assert light["meaning"] == "delta"
    first = np.asarray(own["rollouts"]["sync"]["actions"][0])
    np.testing.assert_allclose(first[:3], 0.1 * np.arange(1, 4) / 4 + 0.02, atol=1e-6)  # state + the first step
    assert_same_answers(light, own, light_venv)


@pytest.fixture
def served_checkpoint(tiny_checkpoint) -> Iterator[str]:
    """``dexvla serve`` of the tiny real checkpoint in a child process: its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "dexvla", "serve", str(tiny_checkpoint), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        first = proc.stdout.readline()
        assert first.startswith("serving "), first + proc.stderr.read()[-3000:]
        yield first.split(" on ")[-1].strip()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_a_fresh_venv_drives_a_served_checkpoint_like_dexvlas_client(light_venv, served_checkpoint, tmp_path):
    start = time.monotonic()
    light = drive_from_venv(light_venv, served_checkpoint, 6, tmp_path)
    own = drive_with_dexvla(served_checkpoint, 6)
    assert light["info"]["policy"] == "oft" and time.monotonic() - start < 300
    assert_same_answers(light, own, light_venv)
