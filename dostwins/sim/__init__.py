"""Physics backends and batches of twins: the same scenes on MuJoCo C (``mujoco``, CPU, the default) or on MuJoCo
Warp (``mjwarp``: many worlds on a GPU, or Warp's CPU device).

    from dostwins.sim import TwinBatch
    batch = TwinBatch("pick_cube", worlds=256, backend="mjwarp", controller="joint")

:mod:`.physics` holds the interface, :mod:`.mjwarp` the Warp backend and :mod:`.kernels` its drive kernels,
:mod:`.batch` the batch of twins, :mod:`.vector` the Gymnasium vector env over it, :mod:`.device_step` whole
control steps on the mjwarp device (controllers :mod:`.device_controllers`, IK :mod:`.device_ik`, cameras
:mod:`.device_cameras`) and :mod:`.device_vector` the vector env over them (torch tensors on the device),
:mod:`.options` the backend names (light: the CLI reads them), :mod:`.support` which tasks compile for MJWarp. The
simulator loads on first use of a name that needs it.
"""

from __future__ import annotations

from typing import Any

from .options import BACKENDS, DEFAULT_BACKEND, check_backend

_LAZY = {"TwinBatch": "batch", "make_physics": "batch", "Physics": "physics", "MujocoPhysics": "physics",
         "TwinVectorEnv": "vector", "DeviceStep": "device_step", "DeviceCameras": "device_cameras",
         "DeviceVectorEnv": "device_vector"}

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "DeviceCameras", "DeviceStep", "DeviceVectorEnv", "MujocoPhysics",
           "Physics", "TwinBatch", "TwinVectorEnv", "check_backend", "make_physics"]


def __getattr__(name: str) -> Any:  # noqa: ANN401 - the public names, loaded on first use
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
