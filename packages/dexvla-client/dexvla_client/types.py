"""The policy contract's data types: what a policy is given (:class:`Observation`), what it answers
(:class:`ActionChunk`) and how it describes itself (:class:`PolicyInfo`, ``GET /v1/info``). The one definition of
each: dexvla's policies, server and checkpoints use these classes (``dexvla.policies.types`` re-exports them)."""

from __future__ import annotations

from dataclasses import dataclass, field
import numpy as np

# what stored and served actions can be (a dataset's meta.json action_meaning, a chunk's meaning):
# absolute targets in the state's space, per-step changes of the state, offsets from the frame's state, or
# commands in a space of their own (executed as they are, never differenced against the state)
ACTION_MEANINGS = ("absolute", "delta", "relative", "command")


def check_meaning(meaning: str) -> None:
    if meaning not in ACTION_MEANINGS:
        raise ValueError(f"action meaning must be one of {ACTION_MEANINGS}, got {meaning!r}")


@dataclass
class Observation:
    """One step's input: camera images (by camera name or dataset key, uint8 HxWx3), the robot state,
    the instruction; ``step`` is the episode step it belongs to (MemoryVLA stamps its memory with it).
    Real-time chunking (a policy whose info says ``rtc``): ``prefix`` float32 [K, D], the previous chunk's actions
    for this step on (in the served meaning, K <= horizon) that the new chunk continues, and ``delay``, how many of
    them the robot executes while the new chunk is computed (frozen: 0 <= delay <= K)."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    prompt: str
    step: int | None = None
    prefix: np.ndarray | None = None
    delay: int = 0


@dataclass
class ActionChunk:
    """``actions`` float32 [T, D] with their meaning and which dims are grippers: absolute, in the dataset's
    convention (0 closed .. 1 open for a twin's data; a checkpoint's policy clips them to the range its dataset's
    grippers span)."""

    actions: np.ndarray
    meaning: str = "absolute"
    gripper_dims: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_meaning(self.meaning)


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
    rtc: bool = False  # real-time chunking: the policy inpaints a chunk from an observation's prefix (flow policies)

    def __post_init__(self) -> None:
        check_meaning(self.meaning)
