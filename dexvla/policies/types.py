"""The policy contract's data types (no torch): what a policy is given, what it answers, how it describes
itself, and what it knows of the data it was trained on. Shared by the in-process
:class:`~dexvla.policies.runtime.Policy`, checkpoints (``exp.json``'s ``dataset``), the server and its clients.

``Observation``, ``ActionChunk``, ``PolicyInfo`` and ``ACTION_MEANINGS`` are defined once, in the light client
package (``dexvla_client.types``, packages/dexvla-client), which a benchmark's own environment installs without
dexvla; they are re-exported here. ``DatasetInfo`` (what inference knows of the training data) is dexvla's own."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from dexvla_client.types import ACTION_MEANINGS, ActionChunk, Observation, PolicyInfo

if TYPE_CHECKING:  # only its type: DatasetInfo.of is handed a reader (PyAV), this module never opens one
    from ..data.reader import DexdataReader

__all__ = ["ACTION_MEANINGS", "ActionChunk", "DatasetInfo", "Observation", "PolicyInfo"]


@dataclass
class DatasetInfo:
    """What inference needs to know of the training data (a checkpoint's ``exp.json`` ``dataset``, and each entry of
    ``datasets`` when it trained on several): camera names -> jsonl keys in model order, dims, which action dims are
    grippers (kept absolute) or angles (wrapped), and where its dims sit in the model's padded vectors."""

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
    name: str = ""  # the run's name of the dataset (data.datasets' name; what serving picks it by)
    action_index: list[int] = field(default_factory=list)  # model slots of its action dims ([]: the first ones)
    state_index: list[int] = field(default_factory=list)  # model slots of its state dims ([]: action_index)
    prompts: list[str] = field(default_factory=list)  # its prompts (several datasets: a request's picks its stats)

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

    def policy_info(self, policy: str, model: str, horizon: int, image_size: int, stateful: bool = False,
                    rtc: bool = False) -> PolicyInfo:
        """What a server announces of a policy trained on this data (``GET /v1/info``)."""
        return PolicyInfo(policy=policy, model=model, action_dim=self.action_dim, state_dim=self.state_dim,
                          horizon=horizon, meaning=self.action_meaning, gripper_dims=self.gripper_dims,
                          cameras=list(self.cameras), image_size=[image_size, image_size], controller=self.controller,
                          robot=self.robot, stateful=stateful, camera_sizes=dict(self.camera_sizes), rtc=rtc)
