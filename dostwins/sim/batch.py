"""A batch of twins of one task stepped together on a physics backend (``mujoco`` or ``mjwarp``).

    batch = TwinBatch("pick_cube", worlds=64, backend="mjwarp", controller="joint")
    obs = batch.reset({0: 11, 1: 12})                  # world -> seed: {world: observation}
    out = batch.step({0: a0, 1: a1})                   # world -> action: {world: (obs, reward, terminated,
                                                       #                            truncated, info)}

Each world is a :class:`dostwins.env.TwinEnv` (``batch.worlds[i]``): its controller, task, expert and host
``MjData`` work as in a lone twin, and a lone twin's episode with a seed is the batch's world's episode with that
seed (the ``mujoco`` backend bit for bit; ``mjwarp`` to float32). With ``mjwarp``, the end-effector controllers'
IK of all worlds is one computation (:class:`dostwins.robots.batched_ik.BatchedIK`, each world's own solve to float
rounding). Worlds reset on the host and are loaded into the backend; worlds not in a step's actions are left out
of its bookkeeping (with ``mjwarp`` their physics still runs). One renderer, shared, draws every world's cameras
from that world's state and layout.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from ..env import TwinEnv
from ..robots.batched_ik import BatchedIK, supports
from .layout import copy_layout
from .options import DEFAULT_BACKEND, check_backend
from .physics import MujocoPhysics, Physics

if TYPE_CHECKING:
    from .device_ik import DeviceIK

StepResult = tuple[dict[str, Any], float, bool, bool, dict[str, Any]]


def make_physics(backend: str, worlds: list[TwinEnv], device: str | None = None) -> Physics:
    """The physics of ``worlds`` on ``backend`` (one of :data:`BACKENDS`)."""
    check_backend(backend, len(worlds), "make_physics")
    if backend == "mujoco":
        if device not in (None, "cpu"):
            raise ValueError(f"the mujoco backend runs on the CPU, not on {device!r}")
        return MujocoPhysics(worlds)
    from .mjwarp import WarpPhysics

    return WarpPhysics(worlds, device=device)


class TwinBatch:
    def __init__(self, task: str, worlds: int, backend: str = DEFAULT_BACKEND, device: str | None = None,
                 render: bool = True, cameras_on_device: bool = False, device_images: bool = False,
                 ik_on_device: bool | None = None, **env_kwargs: Any):
        """``worlds`` twins of ``task`` built with ``env_kwargs`` (those of :class:`TwinEnv`: robot, controller,
        views, image_size, calibration, depth, scene, render_mode, render_device). ``calibration`` may be a list
        of one controller calibration file per world: each world then has its own drive (gains, damping,
        armature, friction, delay). ``cameras_on_device`` (mjwarp): every world's views rendered in one call on the
        simulation device (:class:`~dostwins.sim.device_cameras.DeviceCameras`: MuJoCo Warp's ray tracer for mesh
        cameras, the splat rasterizer for splat and hybrid ones) and copied to the host for the observations,
        instead of world by world; with ``device_images`` as well, not copied: each observation's images are torch
        uint8 (H, W, 3) views of the device's buffers (a GPU's memory on CUDA), which the next reset or step
        overwrites (an in-process policy reads them on the device before that; copy what is kept).
        ``ik_on_device`` (mjwarp, end-effector controllers): the worlds' IK solved in one computation on the
        simulation device (:class:`~dostwins.sim.device_ik.DeviceIK`, float32) instead of the host's
        :class:`~dostwins.robots.batched_ik.BatchedIK` (float64, each world's own solve to rounding); default: on a
        GPU."""
        check_backend(backend, worlds, "TwinBatch")
        if ik_on_device and backend != "mjwarp":
            raise ValueError(f"TwinBatch.ik_on_device solves on the mjwarp backend's device, not {backend!r}'s")
        if device_images and not cameras_on_device:
            raise ValueError("TwinBatch.device_images leaves the images of cameras_on_device on the device: "
                             "set cameras_on_device=True")
        if cameras_on_device and (backend != "mjwarp" or not render or env_kwargs.get("depth")):
            raise ValueError(f"TwinBatch.cameras_on_device renders the mjwarp backend's worlds' images (not depth): "
                             f"backend {backend!r}, render {render}, depth {bool(env_kwargs.get('depth'))}")
        cal = env_kwargs.get("calibration")
        if isinstance(cal, (list, tuple)):  # one calibration file per world (a drive per world)
            if len(cal) != worlds:
                raise ValueError(f"TwinBatch.calibration: {len(cal)} files for {worlds} worlds")
            self.worlds = [TwinEnv(task, render=False, **{**env_kwargs, "calibration": c}) for c in cal]
            env_kwargs = {**env_kwargs, "calibration": cal[0]}
        else:
            proto = TwinEnv(task, render=False, **env_kwargs)
            self.worlds: list[TwinEnv] = [proto] + [copy.deepcopy(proto) for _ in range(worlds - 1)]
        # one renderer for all worlds: each world's layout is copied into its model before drawing
        self.viewer = TwinEnv(task, render=True, **env_kwargs) if render and not cameras_on_device else None
        if self.viewer is not None:
            for w in self.worlds:
                w.depth = self.viewer.depth
        self.backend = backend
        self.physics = make_physics(backend, self.worlds, device)
        ctl = self.worlds[0].controller
        # mjwarp: the worlds' IK in one computation (on the host, or on a GPU the device's); mujoco keeps each world's
        # own solve, so that a world's episode is the lone twin's bit for bit
        self.ik: BatchedIK | DeviceIK | None = None
        if backend == "mjwarp" and worlds > 1 and hasattr(ctl, "ee_targets") and supports(ctl.ik):
            iks = [w.controller.ik for w in self.worlds]
            if self.physics.device.is_cuda if ik_on_device is None else ik_on_device:
                from .device_ik import DeviceIK

                self.ik = DeviceIK(iks, device=self.physics.device)
            else:
                self.ik = BatchedIK(iks)
        self.failed: dict[int, Exception] = {}  # world -> its exception in the last reset or step (isolate=True)
        self.cameras = None
        self.device_images = device_images
        self._images: dict[str, Any] = {}  # view -> (worlds, H, W, 3): the device's last render (on the host, or
        # torch views of it on the device with device_images)
        if cameras_on_device:
            from .device_cameras import DeviceCameras

            self.cameras = DeviceCameras(self.physics, render_mode=env_kwargs.get("render_mode"))

    @property
    def nworld(self) -> int:
        return len(self.worlds)

    def observation(self, i: int) -> dict[str, Any]:
        w = self.worlds[i]
        if self.cameras is not None:
            obs = w.observation()
            if self.device_images:  # views of the device's buffers: no copy
                obs["images"] = {v: a[i] for v, a in self._images.items()}
            else:  # each observation its own pixels
                obs["images"] = {v: a[i].copy() for v, a in self._images.items()}
            return obs
        if self.viewer is None:
            return w.observation()
        copy_layout(w.model, self.viewer.model)
        return w.observation(self.viewer.renderer)

    def reset(self, seeds: Mapping[int, int | None], isolate: bool = False) -> dict[int, dict[str, Any]]:
        """Reset worlds (world -> episode seed); their first observations. An exception of one world's reset or
        observation (its task's layout, say) is raised, or with ``isolate`` kept in :attr:`failed` (world ->
        exception) and that world left out, the others reset as without it."""
        self.failed = {}
        ok = []
        for i, seed in seeds.items():
            if self._guard(i, self.worlds[i].reset, seed=seed):
                ok.append(i)
        if ok:
            self.physics.load(ok)
            self._render()
        obs = {i: o for i in ok if (o := self._guard(i, self.observation, i)) is not None}
        self._raise_unless(isolate)
        return obs

    def step(self, actions: Mapping[int, np.ndarray], isolate: bool = False) -> dict[int, StepResult]:
        """One control step of the worlds given actions (world -> action). An exception of one world's own code
        (its controller's targets, its task's sampling, step bookkeeping and checks, its observation) is raised,
        or with ``isolate`` kept in :attr:`failed` (world -> exception) and that world left out of the rest of
        the step and of the results; the shared physics' own exceptions are always raised."""
        self.failed = {}
        targets = self._begin(actions)
        ids = list(targets)
        if ids:
            self.physics.issue(targets)
            first = self.worlds[ids[0]]
            for n in first.physics_chunks():
                self.physics.advance(n, ids)
                self.physics.sync(ids)
                if first.task.sample_hz:
                    ids = [i for i in ids if self._guard(i, self.worlds[i].task.on_sample, self.worlds[i])]
        if ids:
            self._render()
        out = {}
        for i in ids:
            end = self._guard(i, self.worlds[i].end_step, observe=False)
            obs = self._guard(i, self.observation, i) if end is not None else None
            if obs is not None:
                _none, reward, terminated, truncated, info = end
                out[i] = (obs, reward, terminated, truncated, info)
        self._raise_unless(isolate)
        return out

    def _render(self) -> None:
        """With cameras on the device: every world's views at the device's state, one copy to the host (none with
        ``device_images``)."""
        if self.cameras is not None:
            self.cameras.render()
            self._images = self.cameras.torch() if self.device_images else self.cameras.numpy()

    def _begin(self, actions: Mapping[int, np.ndarray]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Each world's (arm joint targets, gripper controls) for its action, kept as its ``last_targets``: each
        world's controller alone, or with :attr:`ik` the tool poses per world and one IK solve for all."""
        if self.ik is None or len(actions) < 2:
            return {i: t for i, a in actions.items() if (t := self._guard(i, self.worlds[i].begin_step, a)) is not None}
        cmd = {i: c for i, a in actions.items() if (c := self._guard(i, self._ee_command, i, a)) is not None}
        if not cmd:
            return {}
        ids = list(cmd)
        q = self.ik.solve(*(np.stack([cmd[i][k] for i in ids]) for k in range(3)), worlds=ids)
        out = {}
        for row, i in enumerate(ids):
            out[i] = self.worlds[i].last_targets = (q[row], cmd[i][3])
        return out

    def _ee_command(self, i: int, action: np.ndarray) -> tuple[np.ndarray, ...]:
        """World ``i``'s (arm joint positions, tool target positions (A, 3), quaternions (A, 4), gripper controls)
        for an end-effector action: its controller's steps before the IK."""
        w = self.worlds[i]
        c = w.controller
        parts, grips = c.split(action)
        poses = c.ee_targets(w.data, parts)
        return (c.binding.joint_positions(w.data), np.array([p for p, _ in poses]), np.array([q for _, q in poses]),
                c.binding.gripper_ctrl(grips))

    def _guard(self, i: int, fn: Any, *args: Any, **kwargs: Any) -> Any:  # noqa: ANN401
        """``fn(*args, **kwargs)`` for world ``i``; True for a None result, None when it raised (kept in failed)."""
        try:
            out = fn(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 - one world's fault: the caller decides (isolate or raise)
            self.failed[i] = e
            return None
        return True if out is None else out

    def _raise_unless(self, isolate: bool) -> None:
        if self.failed and not isolate:
            i, e = next(iter(self.failed.items()))
            e.add_note(f"(in world {i} of a batch of {self.nworld} {self.worlds[i].task.id} twins)")
            raise e

    def close(self) -> None:
        self.physics.close()
        if self.viewer is not None:
            self.viewer.close()
