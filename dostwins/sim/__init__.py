"""Physics backends and batches of twins: the same scenes on MuJoCo C (``mujoco``, CPU, the default) or on MuJoCo
Warp (``mjwarp``: many worlds on a GPU, or Warp's CPU device).

    from dostwins.sim import TwinBatch
    batch = TwinBatch("pick_cube", worlds=256, backend="mjwarp", controller="joint")

:mod:`.physics` holds the interface, :mod:`.mjwarp` the Warp backend and :mod:`.kernels` its drive kernels,
:mod:`.batch` the batch of twins, :mod:`.vector` the Gymnasium vector env over it, :mod:`.support` which tasks
compile for MJWarp.
"""

from .batch import BACKENDS, DEFAULT_BACKEND, TwinBatch, make_physics
from .physics import MujocoPhysics, Physics

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "MujocoPhysics", "Physics", "TwinBatch", "make_physics"]
