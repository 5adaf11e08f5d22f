"""A benchmark environment of another project, in its own process and virtual environment, standing in for a twin.

    env = SideEnv("metaworld:pick-place-v3", views=("corner",), image_size=ImageSize(height=96, width=96))
    obs = env.reset(seed=100000)            # {"images": {view: uint8 HxWx3}, "state": float32[4], "prompt"}
    obs, reward, terminated, truncated, info = env.step(action)   # info: success, progress, steps
    action = env.expert_action()            # the benchmark's scripted policy, for collecting demonstrations

What the evaluator (:class:`dostwins.eval.runner.EpisodeRun`) and the collector (``dostwins.collect._Attempt``,
``env_dataset_meta``) read of a twin it has too: ``controller`` (names, gripper dims, ``meaning`` ``command``),
``task.horizon``, ``task.control_hz``, ``views`` (view -> (camera, size)), ``robot.name``, ``scene.spec.name``,
``expert()``; it records no ``sim`` state.
A task is ``metaworld:<MetaWorld task name>`` (``reach-v3``, ``pick-place-v3``, ... any of its 50); every reset
makes a fresh MetaWorld environment seeded with the episode's seed, so an episode is the same whenever it runs.
The actions are MetaWorld's: the hand's displacement and the gripper's effort in [-1, 1] (commands, not states).
Evaluated, the benchmark's process calls the policy server itself with the light client (:meth:`SideEnv.policy_client`:
its views go from there to the server), as a benchmark of another project calls a dexvla server.
"""

from __future__ import annotations

import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from dexvla.data.imagesize import ImageSize

from . import PREFIX, is_external
from .side import side_python

WORKER = Path(__file__).with_name("metaworld_worker.py")
DEFAULT_VIEWS = ("corner",)
DEFAULT_SIZE = ImageSize(height=96, width=96)
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "grip"]
MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")


class SideEnvError(RuntimeError):
    """The side environment refused a request or died; the message says which and why."""


@dataclass
class _Controller:
    """What an evaluator or collector asks of a twin's controller."""

    meaning: str = "command"  # MetaWorld's actions: displacements and effort in [-1, 1], not states

    def action_names(self) -> list[str]:
        return list(ACTION_NAMES)

    def state_names(self) -> list[str]:
        return list(STATE_NAMES)

    def gripper_dims(self) -> list[int]:
        return [3]

    def periodic_dims(self) -> list[int]:
        return []


@dataclass
class _Task:
    id: str
    horizon: int = 500
    control_hz: float = 80.0
    robots: tuple[str, ...] = ("sawyer",)
    vars: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Named:
    name: str

    @property
    def spec(self) -> _Named:
        return self


class _Expert:
    """The benchmark's scripted policy, as a twin's expert is asked: ``act(env)``."""

    def act(self, env: SideEnv) -> np.ndarray:
        return env.expert_action()


class SideEnv:
    def __init__(self, task: str, views: tuple[str, ...] | None = None, image_size: ImageSize | None = None,
                 benchmark_python: str | Path | None = None):
        if not is_external(task):
            raise ValueError(f"SideEnv runs {PREFIX}<task> tasks, got {task!r}")
        self.name = task[len(PREFIX):]
        self.size = image_size or DEFAULT_SIZE
        self.views = {v: (v, self.size) for v in (views or DEFAULT_VIEWS)}  # view -> (its camera, its size)
        self.task = _Task(task)
        self.controller = _Controller()
        self.robot, self.scene = _Named("sawyer"), _Named("metaworld")
        self.prompt = self.name.removesuffix("-v3").replace("-", " ")
        self.steps = 0
        python = benchmark_python or side_python("metaworld")
        self.proc = subprocess.Popen([str(python), str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL)

    # ---- the frames
    def _ask(self, **req: Any) -> dict[str, Any]:
        out = self._ask_raw(**req)
        if "error" in out:
            raise SideEnvError(f"{self.task.id}: {out['error']}")
        return out

    def _ask_raw(self, **req: Any) -> dict[str, Any]:
        data = msgpack.packb(req, use_bin_type=True)
        try:
            self.proc.stdin.write(struct.pack(">I", len(data)) + data)
            self.proc.stdin.flush()
            head = self.proc.stdout.read(4)
            if len(head) < 4:
                raise EOFError
            (n,) = struct.unpack(">I", head)
            out = msgpack.unpackb(self.proc.stdout.read(n), raw=False)
        except (OSError, EOFError, ValueError) as e:
            raise SideEnvError(f"{self.task.id}: the MetaWorld process ended (exit {self.proc.poll()}) during "
                               f"{req.get('op')}: {type(e).__name__}") from None
        return out

    def _obs(self, out: dict[str, Any]) -> dict[str, Any]:
        h, w = self.size.height, self.size.width
        images = {v: np.frombuffer(out["images"][v], dtype=np.uint8).reshape(h, w, 3) for v in self.views}
        return {"images": images, "state": np.asarray(out["state"], dtype=np.float32), "prompt": self.prompt}

    # ---- a twin's interface
    def reset(self, seed: int | None = None) -> dict[str, Any]:
        out = self._ask(op="open", task=self.name, views=list(self.views), width=self.size.width,
                        height=self.size.height, seed=int(seed or 0))
        self.task.horizon, self.task.control_hz = int(out["horizon"]), float(out["fps"])
        self.steps = 0
        return self._obs(out)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        out = self._ask(op="step", action=[float(a) for a in np.asarray(action).reshape(-1)])
        self.steps += 1
        success = bool(out["success"])
        truncated = (self.steps >= self.task.horizon or bool(out["truncated"])) and not success
        info = {"success": success, "progress": {"reward": float(out["reward"])}, "steps": self.steps}
        return self._obs(out), float(success), success, truncated, info

    def expert_action(self) -> np.ndarray:
        return np.asarray(self._ask(op="expert")["action"], dtype=np.float32)

    def expert(self) -> _Expert:
        return _Expert()

    def policy_client(self, url: str, token: str, timeout: float, scheme: str, replan: int | None, session: str
                      ) -> SidePolicy:
        """The policy server at ``url`` called from the benchmark's own process by the light client (its images go
        from there to the server): what the evaluator asks for each step instead of calling it itself."""
        self._ask(op="policy", url=url, token=token, timeout=float(timeout), scheme=scheme, replan=replan,
                  session=session, prompt=self.prompt)
        return SidePolicy(self)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                data = msgpack.packb({"op": "close"})
                self.proc.stdin.write(struct.pack(">I", len(data)) + data)
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()


class SidePolicy:
    """A light-client ``DexClient`` living in the side process, called as the evaluator calls its own: ``act(obs)``
    (the side process's current observation), ``close()``; its failures raised as the light client raises them."""

    def __init__(self, env: SideEnv):
        self.env = env

    def act(self, _obs: Any = None) -> np.ndarray:  # noqa: ANN401 - the observation is the side process's
        from dexvla.serve.client import ServerError

        out = self.env._ask_raw(op="act")
        kind = out.get("kind")
        if kind == "timeout":
            raise TimeoutError(out["error"])
        if kind == "server":
            raise ServerError(int(out.get("status", 500)), out["error"])
        if kind == "value":
            raise ValueError(out["error"])
        if kind == "os":
            raise ConnectionError(out["error"])
        if "error" in out:
            raise SideEnvError(f"{self.env.task.id}: {out['error']}")
        return np.asarray(out["action"], dtype=np.float32)

    def close(self) -> None:
        if self.env.proc.poll() is None:
            self.env._ask(op="policy_close")


_CACHED: dict[tuple, SideEnv] = {}


def cached_side_env(task: str, views: tuple[str, ...] | None, image_size: ImageSize | None) -> SideEnv:
    """The process's side environment for these arguments (its worker process reused across episodes)."""
    key = (task, views, image_size)
    if key not in _CACHED:
        for env in _CACHED.values():
            env.close()
        _CACHED.clear()
        _CACHED[key] = SideEnv(task, views, image_size)
    return _CACHED[key]
