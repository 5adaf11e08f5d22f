"""The policy contract's data types (no torch): what a policy is given, what it answers, how it describes
itself, and what it knows of the data it was trained on. Shared by the in-process
:class:`~dexvla.policies.runtime.Policy`, checkpoints (``exp.json``'s ``dataset``), the server and its clients."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # only its type: DatasetInfo.of is handed a reader (PyAV), this module never opens one
    from ..data.reader import DexdataReader

from ..config import ACTION_MEANINGS  # what stored (and served) actions can be: one list, a leaf's


@dataclass
class Observation:
    """One step's input: camera images (by camera name or dataset key, uint8 HxWx3), the robot state,
    the instruction; ``step`` is the episode step it belongs to (MemoryVLA stamps its memory with it)."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    prompt: str
    step: int | None = None


@dataclass
class ActionChunk:
    """``actions`` float32 [T, D] with their meaning and which dims are grippers: absolute, in the dataset's
    convention (0 closed .. 1 open for a twin's data; a checkpoint's policy clips them to the range its dataset's
    grippers span)."""

    actions: np.ndarray
    meaning: str = "absolute"
    gripper_dims: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.meaning not in ACTION_MEANINGS:
            raise ValueError(f"action meaning must be one of {ACTION_MEANINGS}, got {self.meaning!r}")


@dataclass
class PolicyInfo:
    """What a client needs to drive a policy (``GET /v1/info``): the chunk's shape and meaning, which dims
    are grippers, the cameras in the order ``/process_frame`` images map to, the image size the model
    consumes (other sizes are resized), and the controller and robot the actions were recorded for."""

    policy: str
    model: str
    action_dim: int
    state_dim: int
    horizon: int
    meaning: str
    gripper_dims: list[int]
    cameras: list[str]
    image_size: list[int]
    controller: str = ""
    robot: str = ""
    stateful: bool = False
    camera_sizes: dict[str, list[int]] = field(default_factory=dict)  # as recorded: camera -> [height, width]

    def __post_init__(self) -> None:
        if self.meaning not in ACTION_MEANINGS:
            raise ValueError(f"action meaning must be one of {ACTION_MEANINGS}, got {self.meaning!r}")


@dataclass
class DatasetInfo:
    """What inference needs to know of the training data (a checkpoint's ``exp.json`` ``dataset``): camera names ->
    jsonl keys in model order, dims, and which action dims are grippers (kept absolute) or angles (wrapped)."""

    cameras: dict[str, str]
    state_dim: int
    action_dim: int
    non_delta_dims: list[int]
    periodic_dims: list[int]
    periodic_range: float
    action_meaning: str = "absolute"  # what the dataset's actions are: dexvla.data.meaning.ACTION_MEANINGS
    controller: str = ""  # the controller that consumes them (twin datasets record it), e.g. "ee_abs"
    robot: str = ""
    camera_sizes: dict[str, list[int]] = field(default_factory=dict)  # camera name -> [height, width] recorded

    @classmethod
    def empty(cls) -> DatasetInfo:
        """The base a saved ``dataset`` section is read onto (fields it lacks keep these)."""
        return cls({}, 0, 0, [], [], 0.0)

    @classmethod
    def of(cls, reader: DexdataReader, image_keys: list[str]) -> DatasetInfo:
        meta = reader.meta
        names = {c.key: c.name for c in meta.cameras}
        table = reader.table(0)
        return cls(cameras={names[k]: k for k in image_keys}, state_dim=int(table.state.shape[1]),
                   action_dim=int(table.action.shape[1]), non_delta_dims=list(meta.non_delta_dims),
                   periodic_dims=list(meta.periodic_dims), periodic_range=float(meta.periodic_range),
                   action_meaning=meta.action_meaning,
                   controller=str(meta.extra.get("collect", {}).get("controller", "")), robot=meta.robot or "",
                   camera_sizes={c.name: [c.height, c.width] for c in meta.cameras if c.key in image_keys})

    @property
    def gripper_dims(self) -> list[int]:
        """The action dims that are grippers: the non-delta dims (kept absolute by every action mode)."""
        return list(self.non_delta_dims)

    def policy_info(self, policy: str, model: str, horizon: int, image_size: int, stateful: bool = False) -> PolicyInfo:
        """What a server announces of a policy trained on this data (``GET /v1/info``)."""
        return PolicyInfo(policy=policy, model=model, action_dim=self.action_dim, state_dim=self.state_dim,
                          horizon=horizon, meaning=self.action_meaning, gripper_dims=self.gripper_dims,
                          cameras=list(self.cameras), image_size=[image_size, image_size], controller=self.controller,
                          robot=self.robot, stateful=stateful, camera_sizes=dict(self.camera_sizes))
