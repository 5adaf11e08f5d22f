"""Whole control steps of a ``mjwarp`` batch on its device: actions in, state, success and progress out, nothing
on the host.

    phys = TwinBatch("pick_cube", 4096, backend="mjwarp", controller="ee_abs", render=False).physics
    step = DeviceStep(phys)
    step.reset({i: i for i in range(4096)})          # host resets, loaded into the device (TwinBatch.reset)
    out = step.step(actions)                         # (nworld, action_dim) on the device: a warp array or torch
    out.state, out.success, out.progress, out.steps, out.done   # warp arrays (nworld, ...), still on the device

One step is the controller (:mod:`dostwins.sim.device_controllers`: joint targets clipped to the action bounds, or
the end-effector controllers' tool poses solved by the batched IK kernels; gripper commands to controls), the
drive's delay schedule and every physics step of the control period (:mod:`dostwins.sim.kernels`), kinematics and
collision at the final state (what the host's ``update_poses`` and ``mj_collision`` give the task), the task's
check kernel (:mod:`dostwins.tasks.device_checks`), the controller's state and the episode clock: all of it one
graph (a CUDA graph on a GPU), captured on the second step and replayed. A world's action with NaN or inf is not
applied (that world holds its last targets) and the world is flagged in ``invalid``, where the host path raises.

What stays on the host: resets (an episode's layout is drawn and settled in MuJoCo C, then loaded with a reset
mask), images of cameras with a colour calibration or background photo (the host renderer reads host state:
:meth:`dostwins.sim.mjwarp.WarpPhysics.sync` first; every other camera, mesh, splat or hybrid, renders on the device
with ``cameras=``) and tasks with no device check. A task that samples events within a control step (push_buttons)
runs its sample kernel after each sampled chunk, as the host calls ``on_sample``. The end-effector controllers' IK
is float32 on the device: their joint targets agree with the host solve's within 1e-4 rad where it converges
(measured 1e-5, tests/dostwins/sim/test_device_ik.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import warp as wp

from ..tasks.device_checks import CheckInputs, DeviceCheck, contact_touch
from .device_cameras import DeviceCameras
from .device_controllers import DeviceController
from .replay import GraphReplay

if TYPE_CHECKING:
    from ..env import TwinEnv
    from .mjwarp import WarpPhysics


@wp.kernel
def episode_clock(
    # Task:
    horizon: int,
    # Data in:
    success_in: wp.array[int],
    bad_in: wp.array[int],
    # Data out:
    invalid_out: wp.array[int],
    steps_out: wp.array[int],
    done_out: wp.array[int],
) -> None:
    # bad_in: this step's action held NaN or inf; invalid_out: some action did since the reset
    w = wp.tid()
    if bad_in[w] != 0:
        invalid_out[w] = 1
    steps_out[w] = steps_out[w] + 1
    done_out[w] = int(success_in[w] != 0 or invalid_out[w] != 0 or steps_out[w] >= horizon)


def device_check_of(env: TwinEnv) -> DeviceCheck:
    """``env``'s task's device check; a ValueError naming the task when it has none."""
    task = env.task
    check = task.device_check(env)
    if check is None:
        raise ValueError(f"task {task.id!r} has no device check (it is judged on the host)")
    if task.sample_hz and check.sample_kernel is None:
        raise ValueError(f"task {task.id!r} tracks events within a control step and its check has no sample kernel")
    return check


class DeviceJudge:
    """A task's success and progress for every world of a :class:`WarpPhysics`, computed on its device from the
    device state: kinematics and collision at the current state, then the contact groups and the check kernel.
    A task that tracks events keeps them in :attr:`memory` (world, slot), written by its sample kernel
    (:meth:`launch_sample`) and, at a reset, from the host task (:meth:`remember`)."""

    def __init__(self, physics: WarpPhysics, check: DeviceCheck | None = None):
        env = physics.worlds[0]
        self.check = check or device_check_of(env)
        self.physics = physics
        n, dev = physics.nworld, physics.device
        names = [env.model.body(i).name for i in range(env.model.nbody)]
        c = self.check
        with wp.ScopedDevice(dev):
            self.body_group = wp.array(np.array(c.body_groups(names), dtype=np.int32).reshape(
                env.model.nbody, len(c.groups)), dtype=int)
            self.touch = wp.zeros((n, env.model.nbody, len(c.groups)), dtype=int)
            self.bodies, self.sites = (wp.array(np.array(v or (0,), dtype=np.int32), dtype=int)
                                       for v in (c.bodies, c.sites))
            self.qadr = wp.array(np.array(c.qadr, dtype=np.int32), dtype=int)  # its length: the kernels' count
            self.values = wp.array(np.array(c.values or (0.0,), dtype=np.float32), dtype=float)
            self.memory = wp.zeros((n, max(1, c.memory_size)), dtype=int)
            self.success = wp.zeros(n, dtype=int)
            self.progress = wp.zeros((n, max(1, len(c.progress))), dtype=float)
        d = physics.d  # the check's inputs, fixed arrays: built once
        self.inputs = CheckInputs()
        self.inputs.body, self.inputs.site, self.inputs.qadr, self.inputs.value = (self.bodies, self.sites, self.qadr,
                                                                                   self.values)
        self.inputs.qpos, self.inputs.xpos, self.inputs.site_xpos = d.qpos, d.xpos, d.site_xpos
        self.inputs.touch, self.inputs.memory = self.touch, self.memory

    def remember(self, ids: Any) -> None:  # noqa: ANN401 - world ids
        """Worlds ``ids``' memory rows from their host tasks' state (after a reset or a restored state)."""
        if self.check.memory is None:
            return
        host = self.memory.numpy()
        for i in ids:
            host[i] = self.check.memory(self.physics.worlds[i])
        self.memory.assign(host)

    def launch_sample(self) -> None:
        """The task's sample kernel at the current state (after a sampled chunk of physics steps)."""
        p = self.physics
        if self.check.sample_kernel is not None:
            wp.launch(self.check.sample_kernel, dim=p.nworld, inputs=[self.qadr, self.values, p.d.qpos],
                      outputs=[self.memory], device=p.device)

    def launch(self) -> None:
        """Judge every world at its current device state (launches only: capturable in a graph)."""
        p = self.physics
        m, d, mjw = p.m, p.d, p._mjw
        mjw.kinematics(m, d)
        mjw.collision(m, d)
        self.touch.zero_()
        wp.launch(contact_touch, dim=d.naconmax,
                  inputs=[m.geom_bodyid, self.body_group, d.nacon, d.contact.geom, d.contact.worldid],
                  outputs=[self.touch], device=p.device)
        wp.launch(self.check.kernel, dim=p.nworld, inputs=[self.inputs], outputs=[self.success, self.progress],
                  device=p.device)

    def judge(self) -> tuple[np.ndarray, np.ndarray]:
        """(success (nworld,) bool, progress (nworld, nprogress)) on the host, judged now."""
        with wp.ScopedDevice(self.physics.device):
            self.launch()
        return self.success.numpy().astype(bool), self.progress.numpy()[:, :len(self.check.progress)]


@dataclass
class DeviceStepResult:
    """A step's outputs: warp arrays on the device, overwritten by the next step (copy what you keep)."""

    state: Any  # (nworld, state_dim) float32: the controller's state (as ``Controller.state``)
    success: Any  # (nworld,) int32: the task's success now
    progress: Any  # (nworld, nprogress) float32: its progress columns (``DeviceStep.progress_names``)
    steps: Any  # (nworld,) int32: control steps since the world's reset
    done: Any  # (nworld,) int32: success, an invalid action, or the task's horizon reached
    invalid: Any  # (nworld,) int32: an action held NaN or inf since the reset (the world held its targets)
    images: dict[str, Any] | None = None  # view -> (nworld, H, W, 3) uint8 with ``cameras`` (DeviceCameras)


class DeviceStep:
    def __init__(self, physics: WarpPhysics, horizon: int | None = None, graph: bool | None = None,
                 cameras: DeviceCameras | None = None):
        """Control steps of every world of ``physics`` (a :class:`WarpPhysics` whose worlds run the ``joint``,
        ``ee_abs`` or ``ee_delta`` controller and a task with a device check). ``horizon``: control steps after which
        a world is done (default the task's; an evaluation's cap on episode length). ``graph``: capture the step as
        one graph and replay it (default: as the physics does; Warp captures on its CPU device too). ``cameras``:
        the worlds' images rendered on the device after every reset and step (:class:`DeviceCameras`; launched
        after the step's graph: the ray tracer's BVH refit is not captured)."""
        env = physics.worlds[0]
        self.physics = physics
        self.controller = DeviceController(physics)
        self.judge = DeviceJudge(physics)
        self.progress_names = self.judge.check.progress
        self.chunks = env.physics_chunks()  # the control period, split where the task samples events
        self.horizon = int(env.task.horizon if horizon is None else horizon)
        if self.horizon < 1:
            raise ValueError(f"DeviceStep.horizon must be >= 1, got {self.horizon}")
        self.replay = GraphReplay(physics.device, physics.graph if graph is None else graph)  # one key: the step
        n = physics.nworld
        with wp.ScopedDevice(physics.device):
            self.actions = wp.zeros((n, self.controller.action_dim), dtype=float)
            self.targets = wp.array(np.tile(env.data.ctrl[env.drive.actuators].astype(np.float32), (n, 1)),
                                    dtype=float)
            self.state = wp.zeros((n, self.controller.state_dim), dtype=float)
            self.steps = wp.zeros(n, dtype=int)
            self.done = wp.zeros(n, dtype=int)
            self.invalid = wp.zeros(n, dtype=int)
        self.cameras = cameras
        if cameras is not None and cameras.physics is not physics:
            raise ValueError("DeviceStep: the cameras render another physics' worlds")
        self.result = DeviceStepResult(self.state, self.judge.success, self.judge.progress, self.steps, self.done,
                                       self.invalid)

    @property
    def nworld(self) -> int:
        return self.physics.nworld

    @property
    def graph(self) -> bool:
        """Whether the step is captured as one graph and replayed."""
        return self.replay.enabled

    def reset(self, seeds: Mapping[int, int | None]) -> DeviceStepResult:
        """Reset worlds (world -> episode seed) on the host and load them into the device; their clocks restart.
        The targets the reset worlds hold are their home controls."""
        p = self.physics
        ids = list(seeds)
        for i, seed in seeds.items():
            p.worlds[i].reset(seed=seed)
        p.load(ids)
        self.judge.remember(ids)
        self.controller.reset(ids)
        host = {a: v.numpy() for a, v in (("steps", self.steps), ("done", self.done), ("invalid", self.invalid),
                                          ("targets", self.targets))}
        for i in ids:
            w = p.worlds[i]
            host["steps"][i] = host["done"][i] = host["invalid"][i] = 0
            host["targets"][i] = w.data.ctrl[w.drive.actuators]
        for a, v in host.items():
            getattr(self, a).assign(v)
        with wp.ScopedDevice(p.device):
            self.judge.launch()
            self.controller.launch_state(self.state)
        self._render()
        return self.result

    def step(self, actions: Any) -> DeviceStepResult:  # noqa: ANN401 - a warp array, torch tensor or numpy array
        """One control step of every world with ``actions`` (nworld, action_dim); the results stay on the device."""
        p = self.physics
        src = actions
        if not isinstance(src, wp.array):
            src = wp.from_torch(src) if type(src).__module__.startswith("torch") else wp.array(
                np.asarray(src, dtype=np.float32), dtype=float, device=p.device)
        if tuple(src.shape) != tuple(self.actions.shape):
            raise ValueError(f"DeviceStep.step: actions of shape {tuple(src.shape)}, expected "
                             f"{tuple(self.actions.shape)} (worlds, action dims)")
        with wp.ScopedDevice(p.device):
            wp.copy(self.actions, src)
        self.replay.run("step", self._launch_step)
        self._render()
        return self.result

    def _render(self) -> None:
        if self.cameras is not None:
            self.result.images = self.cameras.render(kinematics=False)  # the judge's launch ran them

    def _launch_step(self) -> None:
        p = self.physics
        self.controller.launch_targets(self.actions, self.targets)
        p.issue_device(self.targets)
        for n in self.chunks:
            p.launch_period(n)
            self.judge.launch_sample()  # launches nothing for a task with no sample kernel
        self.judge.launch()
        self.controller.launch_state(self.state)
        wp.launch(episode_clock, dim=p.nworld, inputs=[self.horizon, self.judge.success, self.controller.bad],
                  outputs=[self.invalid, self.steps, self.done], device=p.device)
