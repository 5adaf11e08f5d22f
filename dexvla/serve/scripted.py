"""Policies that need no trained model, behind the same interface as a checkpoint's
:class:`~dexvla.policies.runtime.Policy` (``info``, ``reset``, ``act_batch``, sessions):

- :class:`ScriptedPolicy`: a deterministic chunk computed from the state and the step, so a client's
  execution schemes and an evaluator's bookkeeping can be checked against exact expected actions; its
  ``fault`` option makes it misbehave on purpose (NaN, wrong shape, crash, hang) to test isolation.
- :class:`MeanActionPolicy`: a checkpoint's dataset-mean action at every step, the baseline a trained
  policy must beat.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..data.transforms import from_delta
from ..fields import from_dict
from ..policies.checkpoint import read_checkpoint
from ..policies.types import ActionChunk, Observation, PolicyInfo

FAULTS = ("", "nan", "shape", "crash", "hang", "error")


@dataclass
class ScriptedSpec:
    """``actions[k] = base + (k + 1) * rate`` for dims that move, where ``base`` is the state for absolute
    chunks and 0 for delta/relative ones; gripper dims hold ``gripper``. With ``fault`` the policy turns bad
    after ``fault_after`` good chunks.

    Args:
        state_dim: dims of the state and of each action.
        horizon: actions per chunk.
        rate: what each step of a chunk adds to a moving dim.
        meaning: absolute | delta | relative, the chunks' meaning.
        gripper_dims: the dims that are grippers (they hold ``gripper``).
        gripper: the value every gripper dim holds.
        cameras: the camera names the policy takes, in order.
        image_size: pixels per side of the image the policy says it consumes.
        camera_size: [height, width] the cameras record ([]: unknown).
        controller: the controller the actions are for ("": unknown).
        fault: "" (none) | nan (answers NaN) | shape (one dim too many) | crash (kills its process) | hang (sleeps
            hang_s) | error (raises).
        fault_after: good chunks before the fault starts.
        hang_s: seconds a hang lasts.
        stateful: count steps per session (a stand-in for MemoryVLA's memory).
        latency_s: seconds one chunk takes (to model a slow policy).
    """

    state_dim: int = 4
    horizon: int = 4
    rate: float = 0.01
    meaning: str = "absolute"
    gripper_dims: list[int] = field(default_factory=list)
    gripper: float = 1.0
    cameras: list[str] = field(default_factory=lambda: ["main"])
    image_size: int = 64
    camera_size: list[int] = field(default_factory=list)
    controller: str = ""
    fault: str = ""
    fault_after: int = 0
    hang_s: float = 3600.0
    stateful: bool = False
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        if self.fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {self.fault!r}")


class ScriptedPolicy:
    def __init__(self, spec: ScriptedSpec):
        self.spec = spec
        self.calls = 0
        self.steps = 0  # steps of the current session (stateful spec)

    @classmethod
    def from_json(cls, text: str) -> ScriptedPolicy:
        try:
            data = json.loads(text)
        except ValueError as e:
            raise ValueError(f"scripted policy spec is not JSON: {e}") from None
        return cls(from_dict(ScriptedSpec, data, "scripted policy spec"))

    @property
    def stateful(self) -> bool:
        return self.spec.stateful

    def info(self) -> PolicyInfo:
        s = self.spec
        return PolicyInfo(policy="scripted", model="scripted", action_dim=s.state_dim, state_dim=s.state_dim,
                          horizon=s.horizon, meaning=s.meaning, gripper_dims=list(s.gripper_dims),
                          cameras=list(s.cameras), image_size=[s.image_size, s.image_size], stateful=s.stateful,
                          controller=s.controller,
                          camera_sizes={c: list(s.camera_size) for c in s.cameras} if s.camera_size else {})

    def reset(self) -> None:
        self.steps = 0

    def session_state(self) -> Any:
        return self.steps

    def load_session_state(self, state: Any) -> None:
        self.steps = 0 if state is None else int(state)

    def chunk(self, state: np.ndarray, offset: int = 0) -> np.ndarray:
        """The chunk for ``state`` (``offset`` is added to the rate's multiplier: a stateful policy's step)."""
        s = self.spec
        k = np.arange(1, s.horizon + 1, dtype=np.float32)[:, None] + offset
        base = state[None] if s.meaning == "absolute" else np.zeros_like(state)[None]
        out = (base + k * s.rate).astype(np.float32)
        out[:, s.gripper_dims] = s.gripper
        return out

    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]:
        s = self.spec
        out = []
        for obs in observations:
            self.calls += 1
            if s.latency_s:
                time.sleep(s.latency_s)
            bad = s.fault and self.calls > s.fault_after
            if bad and s.fault == "crash":
                os._exit(17)
            if bad and s.fault == "hang":
                time.sleep(s.hang_s)
            if bad and s.fault == "error":
                raise RuntimeError("scripted fault")
            state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
            a = self.chunk(state, self.steps if s.stateful else 0)
            self.steps += 1
            if bad and s.fault == "nan":
                a[:] = np.nan
            if bad and s.fault == "shape":
                a = np.concatenate([a, a[:, :1]], axis=1)
            out.append(ActionChunk(a, s.meaning, list(s.gripper_dims)))
        return out


class MeanActionPolicy:
    """A checkpoint's mean action at every step of its horizon: what a policy that learned nothing would answer.
    The mean of the actions as the dataset stores them (norm stats' ``stored_action``, one per frame, in the
    dataset's own action meaning); norm stats from before they were recorded hold only the model-target
    statistics, whose mean is applied to the current state in a delta or relative mode (a mean step)."""

    stateful = False

    def __init__(self, info: PolicyInfo, mean: np.ndarray, mode: str = "absolute", periodic: list[int] | None = None):
        self._info = info
        self.mean = np.asarray(mean, dtype=np.float32)
        self.mode = mode
        self.periodic = list(periodic or [])

    @classmethod
    def from_checkpoint(cls, folder: str | Path, verify: bool = False, dataset: str = "") -> MeanActionPolicy:
        """The mean action of a checkpoint that :func:`~dexvla.policies.checkpoint.read_checkpoint` passes (the same
        checks as a model's load: manifest, with ``verify`` every file's sha256, no custom code, dims that agree
        with the norm stats); CheckpointError (one line) otherwise. No model is built, nor torch loaded.
        ``dataset``: of a checkpoint trained on several, the one whose mean it answers (name or robot; "": the
        first)."""
        ck = read_checkpoint(folder, verify=verify).serving(dataset)
        info = ck.policy_info(policy="mean_action", model=f"mean action of {ck.folder.name}")
        stored = ck.stats.stats.get("stored_action")
        if stored is not None:
            return cls(info, np.asarray(stored.mean, dtype=np.float32).reshape(-1), "absolute")
        mean = np.asarray(ck.stats.stats["action"].mean, dtype=np.float32).reshape(-1)
        return cls(info, mean, ck.stats.action_mode, list(ck.stats.periodic_dims))

    def info(self) -> PolicyInfo:
        return self._info

    def reset(self) -> None:
        pass

    def session_state(self) -> Any:
        return None

    def load_session_state(self, state: Any) -> None:
        pass

    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]:
        i = self._info
        chunk = np.repeat(self.mean[None], i.horizon, axis=0)
        out = []
        for obs in observations:
            state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
            a = from_delta(chunk, state, self.mode, i.gripper_dims, self.periodic)
            out.append(ActionChunk(np.asarray(a, dtype=np.float32), i.meaning, list(i.gripper_dims)))
        return out
