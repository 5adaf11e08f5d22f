"""The ``mjwarp`` backend: every world of a batch in one MuJoCo Warp model and data on a Warp device.

The scene compiles as it is (``mjwarp.put_model``); the layout fields (:data:`dostwins.sim.layout.LAYOUT_FIELDS`)
get a leading world dimension, so each world keeps its own fixtures, colours, lights and cameras, and so does every
field in which the worlds' models differ (worlds built with their own calibration files: gains, damping, armature,
friction; each world's delay too). The drive's
delay schedule runs in Warp kernels (:mod:`dostwins.sim.kernels`) before each physics step; on a CUDA device one
control period (the kernels and every ``mjwarp.step``) is captured once as a graph (a CUDA graph on a GPU) and
replayed.

Worlds reset on the host (the episode's layout and the settle, in MuJoCo C) and are loaded with a reset mask, so
the other worlds go on untouched and the loaded ones start with no stale contacts or constraint rows. MJWarp
computes in float32, MuJoCo C in float64: the same episode agrees to the tolerances the parity tests state, not
bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from .layout import LAYOUT_FIELDS
from .physics import Physics
from .replay import GraphReplay

if TYPE_CHECKING:
    from ..env import TwinEnv

STATE_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat")
NCONMAX = 128  # contacts per world (the shipped experts peak at 50 in MuJoCo C)
NJMAX = 768  # constraint rows per world (peak 265)


def differing_fields(models: Sequence[mujoco.MjModel]) -> list[str]:
    """The model fields MJWarp can hold per world in which some world's host model differs from the first's
    (drive gains, damping, armature, friction of worlds built with their own calibration files)."""
    import dataclasses

    import mujoco_warp as mjw

    names = [f.name for f in dataclasses.fields(mjw.Model) if getattr(f.type, "shape", ())[:1] == ("*",)]
    first = models[0]
    out = []
    for name in names:
        ref = getattr(first, name, None)
        if isinstance(ref, np.ndarray) and any(m is not first and not np.array_equal(getattr(m, name), ref)
                                               for m in models[1:]):
            out.append(name)
    return out


def default_device() -> str:
    """``cuda`` when Warp sees a GPU, else ``cpu``."""
    import warp as wp

    from ..render.raster import init_warp

    init_warp()
    return "cuda" if wp.is_cuda_available() else "cpu"


class WarpPhysics(Physics):
    name = "mjwarp"

    def __init__(self, worlds: Sequence[TwinEnv], device: str | None = None, nconmax: int = NCONMAX,
                 njmax: int = NJMAX, graph: bool = True, host_book: bool = True):
        """``graph``: capture each control period's launches once and replay them (default; Warp captures on its
        CPU device too). ``host_book``: keep each host world's drive schedule in step (what ``sim_state``
        records); off only for pure-physics timing, where the worlds may all be one host twin."""
        super().__init__(worlds)
        import mujoco_warp as mjw
        import warp as wp

        from ..render.raster import init_warp
        from .kernels import apply_due_targets, issue_targets

        init_warp()

        self._wp, self._mjw = wp, mjw
        self._k_issue, self._k_apply = issue_targets, apply_due_targets
        self.device = wp.get_device(device or default_device())
        self.replay = GraphReplay(self.device, graph)  # one graph per control period's number of physics steps
        self.host_book = host_book
        first = self.worlds[0]
        n = self.nworld
        # per world: the layout fields, and every other field in which a world's model differs (its calibration)
        differ = differing_fields([w.model for w in self.worlds])
        self.batched = (*LAYOUT_FIELDS, *(f for f in differ if f not in LAYOUT_FIELDS))
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(first.model, batch_sizes={f: n for f in self.batched})
            self.d = mjw.put_data(first.model, first.data, nworld=n, nconmax=nconmax, njmax=njmax)
            acts = first.drive.actuators.astype(np.int32)
            delays = np.array([w.drive.delay_steps for w in self.worlds], dtype=np.int32)
            self.nslot = int(delays.max()) // max(1, first.substeps) + 3
            self.actuators = wp.array(acts, dtype=int)
            self.delay = wp.array(delays, dtype=int)
            self.tick = wp.zeros(n, dtype=int)
            self.ring = wp.zeros((n, self.nslot, len(acts)), dtype=float)
            self.ring_due = wp.full((n, self.nslot), -1, dtype=int)
            self.ring_head = wp.zeros(n, dtype=int)
            self.targets = wp.zeros((n, len(acts)), dtype=float)
            self.issuing = wp.zeros(n, dtype=int)
        self.load(range(n))

    @property
    def graph(self) -> bool:
        """Whether control periods are captured as graphs and replayed."""
        return self.replay.enabled

    # ---- worlds in
    def load(self, ids: Sequence[int]) -> None:
        ids = list(ids)
        if not ids:
            return
        wp, mjw = self._wp, self._mjw
        mask = np.zeros(self.nworld, dtype=bool)
        mask[ids] = True
        with wp.ScopedDevice(self.device):
            mjw.reset_data(self.m, self.d, reset=wp.array(mask, dtype=bool))
            for f in STATE_FIELDS:
                self._scatter(getattr(self.d, f), ids, lambda i, f=f: getattr(self.worlds[i].data, f))
            self._scatter(self.d.time, ids, lambda i: self.worlds[i].data.time)
            for f in self.batched:
                self._scatter(getattr(self.m, f), ids, lambda i, f=f: getattr(self.worlds[i].model, f))
            tick, due, ring, head = (a.numpy() for a in (self.tick, self.ring_due, self.ring, self.ring_head))
            for i in ids:
                step, pending = self.worlds[i].drive.schedule()
                if len(pending) > self.nslot:
                    raise ValueError(f"world {i}: {len(pending)} targets pending, the ring holds {self.nslot}")
                tick[i], due[i], head[i] = step, -1, len(pending)
                for s, (at, ctrl) in enumerate(pending):
                    due[i, s], ring[i, s] = at, ctrl
            for a, v in ((self.tick, tick), (self.ring_due, due), (self.ring, ring), (self.ring_head, head)):
                a.assign(v)

    @staticmethod
    def _scatter(arr, ids: list[int], value) -> None:  # noqa: ANN001 - a warp array, a per-world getter
        host = arr.numpy()
        for i in ids:
            host[i] = value(i)
        arr.assign(host)

    # ---- stepping
    def issue(self, targets: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        if not targets:
            return
        host = np.zeros(self.targets.shape, dtype=np.float32)
        mask = np.zeros(self.nworld, dtype=np.int32)
        for i, (arm, grip) in targets.items():
            host[i] = np.concatenate([arm, grip])
            mask[i] = 1
            if self.host_book:
                self.worlds[i].drive.issue(arm, grip)
        self.targets.assign(host)
        self.issuing.assign(mask)
        self._launch_issue(self.targets)

    def issue_device(self, targets: object) -> None:
        """Every world issues the targets of a device array ``(nworld, actuators)`` (no host copy)."""
        self.issuing.fill_(1)
        self._launch_issue(targets)

    def _launch_issue(self, targets: object) -> None:  # a warp array (nworld, actuators)
        self._wp.launch(self._k_issue, dim=self.nworld, inputs=[targets, self.issuing, self.tick, self.delay],
                        outputs=[self.ring, self.ring_due, self.ring_head], device=self.device)

    def launch_period(self, substeps: int) -> None:
        """The launches of ``substeps`` physics steps of every world (the drive's schedule, then ``mjwarp.step``),
        inside the caller's device scope: capturable in a graph."""
        for _ in range(substeps):
            self._wp.launch(self._k_apply, dim=self.nworld, inputs=[self.actuators, self.ring, self.ring_due],
                            outputs=[self.tick, self.d.ctrl], device=self.device)
            self._mjw.step(self.m, self.d)

    def advance(self, substeps: int, ids: Sequence[int] | None = None) -> None:
        """Advances every world (one launch or graph for all)."""
        self.replay.run(substeps, lambda: self.launch_period(substeps))
        if self.host_book:
            for env in self.worlds:
                env.drive.elapse(env.data, substeps)

    # ---- worlds out
    def sync(self, ids: Sequence[int] | None = None) -> None:
        from ..env import update_poses

        state = {f: getattr(self.d, f).numpy() for f in STATE_FIELDS}
        time = self.d.time.numpy()
        for i in self._ids(ids):
            env = self.worlds[i]
            d = env.data
            for f, v in state.items():
                getattr(d, f)[:] = v[i]
            d.time = float(time[i])
            update_poses(env.model, d)
            mujoco.mj_collision(env.model, d)  # contacts at the synced state (tasks check what touches what)
