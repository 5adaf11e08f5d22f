"""The physics of a batch of worlds: one interface, one implementation per backend.

A batch is a list of :class:`dostwins.env.TwinEnv` worlds of one scene (each with its own ``MjModel`` layout and
``MjData``): the host copy of every world, which controllers, tasks, experts and renderers read. A backend steps
them. :class:`MujocoPhysics` (``mujoco``, the default) steps each world's own ``MjData`` with MuJoCo C, as a lone
``TwinEnv`` does; :class:`dostwins.sim.mjwarp.WarpPhysics` (``mjwarp``) steps all worlds at once on a Warp device
and copies their state back to the host worlds on :meth:`Physics.sync`.

A control step is: :meth:`issue` the targets of the worlds' controllers, :meth:`advance` physics (once, or in
chunks for tasks that sample fast events), :meth:`sync`. A world reset on the host (its seed's layout, the settle
under the home pose) is taken with :meth:`load`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from ..env import TwinEnv


class Physics(ABC):
    name: ClassVar[str]

    def __init__(self, worlds: Sequence[TwinEnv]):
        if not worlds:
            raise ValueError("a batch needs at least one world")
        self.worlds = list(worlds)

    @property
    def nworld(self) -> int:
        return len(self.worlds)

    @abstractmethod
    def load(self, ids: Sequence[int]) -> None:
        """Take worlds ``ids`` as their host copies now are (after a reset or a restored state): MuJoCo state,
        layout fields, the drive's pending targets."""

    @abstractmethod
    def issue(self, targets: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Hand each listed world's (arm joint targets, gripper controls) to its drive now."""

    @abstractmethod
    def advance(self, substeps: int, ids: Sequence[int] | None = None) -> None:
        """Advance worlds ``ids`` (default all) by ``substeps`` physics steps; a backend may step the others too."""

    @abstractmethod
    def sync(self, ids: Sequence[int] | None = None) -> None:
        """Bring host worlds ``ids`` (default all) up to the backend's state: ``qpos``, ``qvel``, controls, time,
        poses and contacts (what tasks and controllers read)."""

    def _ids(self, ids: Sequence[int] | None) -> Sequence[int]:
        return range(self.nworld) if ids is None else ids

    def close(self) -> None:
        pass


class MujocoPhysics(Physics):
    """Each world's own ``MjData`` stepped by MuJoCo C through its drive: the lone ``TwinEnv``'s physics."""

    name = "mujoco"

    def load(self, ids: Sequence[int]) -> None:
        pass  # the host worlds are the state

    def issue(self, targets: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        for i, (arm, grip) in targets.items():
            self.worlds[i].drive.issue(arm, grip)

    def advance(self, substeps: int, ids: Sequence[int] | None = None) -> None:
        for i in self._ids(ids):
            self.worlds[i].drive.advance(self.worlds[i].data, substeps)

    def sync(self, ids: Sequence[int] | None = None) -> None:
        from ..env import update_poses

        for i in self._ids(ids):
            update_poses(self.worlds[i].model, self.worlds[i].data)
