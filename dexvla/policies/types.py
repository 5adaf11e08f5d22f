"""The policy contract's data types (no torch): what a policy is given, what it answers, how it describes
itself. Shared by the in-process :class:`~dexvla.policies.runtime.Policy`, the server and its clients."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ACTION_MEANINGS = ("absolute", "delta", "relative")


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
    """``actions`` float32 [T, D] with their meaning and which dims are grippers (absolute 0..1)."""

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


