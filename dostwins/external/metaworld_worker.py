"""The MetaWorld side of :class:`dostwins.external.sideenv.SideEnv`: run by the side environment's Python (MetaWorld,
its MuJoCo, gymnasium, numpy, msgpack and this project's light client, ``dexvla_client``), it answers requests framed
on stdin with replies framed on stdout. A frame is a 4-byte big-endian length and a msgpack map. Requests (``op``):

- ``open`` {task, views, width, height, seed}: a fresh environment of the task (``Meta-World/MT1``, its task list
  drawn with ``seed``), reset with ``seed``; replies the first observation and the task's facts;
- ``step`` {action}: one environment step; replies the observation, ``reward``, ``success``, ``truncated``;
- ``expert``: the task's scripted policy's action for the current observation;
- ``policy`` {url, token, timeout, scheme, replan, session, prompt}: a light-client ``DexClient`` of that policy
  server, for this process to call itself; ``act``: its action for the current observation (the images go from this
  process to the server); ``policy_close``. A failed call is replied with its ``kind`` (timeout, server, value, os);
- ``close``: ends the process.

An observation is ``images`` (view -> raw RGB bytes, height x width x 3, top row first; drawn without shadows
and reflections, 2.5x faster on a CPU) and ``state`` (the hand's
position and the gripper's opening: the first 4 values of MetaWorld's observation). An error is replied as
``{"error": "<type>: <message>"}`` and the process goes on.
"""

from __future__ import annotations

import os
import struct
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import metaworld  # noqa: E402,F401  (registers the Meta-World environments)
import msgpack  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

STATE_DIMS = 4  # hand x, y, z and the gripper's opening


class Worker:
    def __init__(self) -> None:
        self.env = None
        self.renderer: mujoco.Renderer | None = None
        self.obs: np.ndarray | None = None
        self.policy = None
        self.views: list[str] = []
        self.images: dict = {}  # the current observation's views, as rendered
        self.client = None  # the light client of a policy server (``policy``)
        self.prompt = ""

    def open(self, task: str, views: list[str], width: int, height: int, seed: int) -> dict:
        if task not in ENV_POLICY_MAP:
            raise KeyError(f"no MetaWorld task {task!r} (tasks: {', '.join(sorted(ENV_POLICY_MAP))})")
        self.close_env()
        self.env = gym.make("Meta-World/MT1", env_name=task, seed=int(seed))
        base = self.env.unwrapped
        names = [base.model.camera(i).name for i in range(base.model.ncam)]
        bad = [v for v in views if v not in names]
        if bad:
            raise KeyError(f"no camera {bad[0]!r} in {task} (cameras: {', '.join(names)})")
        self.views = list(views)
        self.renderer = mujoco.Renderer(base.model, int(height), int(width))
        self.policy = ENV_POLICY_MAP[task]()
        self.obs, _info = self.env.reset(seed=int(seed))
        return {**self.observation(), "horizon": int(base.max_path_length), "fps": float(base.metadata["render_fps"]),
                "action_dim": int(self.env.action_space.shape[0]), "cameras": names}

    def observation(self) -> dict:
        base = self.env.unwrapped
        images = {}
        for v in self.views:
            self.renderer.update_scene(base.data, camera=v)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0  # 2.5x faster on a CPU
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self.images[v] = np.ascontiguousarray(self.renderer.render())
            images[v] = self.images[v].tobytes()
        return {"images": images, "state": [float(x) for x in self.obs[:STATE_DIMS]]}

    def step(self, action: list[float]) -> dict:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.env.action_space.shape or not np.isfinite(a).all():
            raise ValueError(f"action must be {self.env.action_space.shape[0]} finite numbers, got shape {a.shape}")
        self.obs, reward, _terminated, truncated, info = self.env.step(np.clip(a, -1.0, 1.0))
        return {**self.observation(), "reward": float(reward), "success": bool(info.get("success", 0.0)),
                "truncated": bool(truncated)}

    def expert(self) -> dict:
        return {"action": [float(x) for x in self.policy.get_action(self.obs)]}

    def connect(self, url: str, token: str, timeout: float, scheme: str, replan: int | None, session: str,
                prompt: str) -> dict:
        from dexvla_client import DexClient, PolicyClient  # the light client: only for a policy server

        self.close_client()
        self.client = DexClient(PolicyClient(url, token, timeout, session=session), scheme, replan=replan)
        self.prompt = prompt
        return {"ok": True}

    def act(self) -> dict:
        from dexvla_client import Observation, ServerError

        state = np.asarray(self.obs[:STATE_DIMS], dtype=np.float32)
        try:
            action = self.client.act(Observation(dict(self.images), state, self.prompt))
        except TimeoutError as e:
            return {"error": str(e), "kind": "timeout"}
        except ServerError as e:
            return {"error": e.message, "status": e.status, "kind": "server"}
        except ValueError as e:
            return {"error": str(e), "kind": "value"}
        except OSError as e:
            return {"error": f"{type(e).__name__}: {e}", "kind": "os"}
        return {"action": [float(x) for x in np.asarray(action).reshape(-1)]}

    def close_client(self) -> dict:
        if self.client is not None:
            self.client.close()
            self.client = None
        return {"ok": True}

    def close_env(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        if self.env is not None:
            self.env.close()
            self.env = None


def read_frame(stream) -> dict | None:  # noqa: ANN001 - a binary stream
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack(">I", head)
    return msgpack.unpackb(stream.read(n), raw=False)


def write_frame(stream, obj: dict) -> None:  # noqa: ANN001
    data = msgpack.packb(obj, use_bin_type=True)
    stream.write(struct.pack(">I", len(data)) + data)
    stream.flush()


def main() -> None:
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # library prints must not corrupt the frames
    worker = Worker()
    while (req := read_frame(stdin)) is not None:
        op = req.get("op")
        if op == "close":
            break
        try:
            if op == "open":
                out = worker.open(req["task"], req["views"], req["width"], req["height"], req["seed"])
            elif op == "step":
                out = worker.step(req["action"])
            elif op == "expert":
                out = worker.expert()
            elif op == "policy":
                out = worker.connect(req["url"], req.get("token", ""), float(req["timeout"]), req["scheme"],
                                     req.get("replan"), req.get("session", ""), req.get("prompt", ""))
            elif op == "act":
                out = worker.act()
            elif op == "policy_close":
                out = worker.close_client()
            else:
                raise ValueError(f"unknown request {op!r}")
        except Exception as e:  # noqa: BLE001 - one bad request is answered, the worker goes on
            out = {"error": f"{type(e).__name__}: {e}"}
        write_frame(stdout, out)
    worker.close_client()
    worker.close_env()


if __name__ == "__main__":
    main()
