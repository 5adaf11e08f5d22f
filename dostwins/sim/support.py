"""Whether a task's scene runs on the mjwarp backend: its model compiled by ``mujoco_warp.put_model`` (on Warp's
CPU device; no GPU needed), which refuses what MJWarp does not implement."""

from __future__ import annotations

import mujoco


def mjwarp_refusal(model: mujoco.MjModel) -> str | None:
    """MJWarp's own words for the feature of ``model`` it lacks, or None when the model compiles for it."""
    import mujoco_warp as mjw
    import warp as wp

    from ..render.raster import init_warp

    init_warp()
    try:
        with wp.ScopedDevice("cpu"):
            mjw.put_model(model)
    except (NotImplementedError, ValueError) as e:
        return str(e) or type(e).__name__
    return None


def mjwarp_support(task: str, robot: str | None = None) -> str:
    """``"yes"`` with where the task is judged (its device check, :mod:`dostwins.sim.device_step`, or the host),
    or ``"no: <why>"`` for a task's scene (with ``robot``, default the task's first)."""
    from ..env import TwinEnv

    env = TwinEnv(task, robot=robot, render=False)
    why = mjwarp_refusal(env.model)
    if why is not None:
        return f"no: {why}"
    if env.task.device_check(env) is None:
        return "yes (success and progress judged on the host)"
    return "yes (success and progress judged on the device too: DeviceStep)"
