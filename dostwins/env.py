"""The twin environment: a task in its scene with a robot, a controller and cameras (plain Python API).

    env = TwinEnv("pick_cube", robot="panda", controller="ee_abs", image_size=ImageSize(height=96, width=128))
    obs = env.reset(seed=3)          # {"images": {"front": HxWx3, "wrist": ...}, "state": float32[D], "prompt": str}
    obs, reward, terminated, truncated, info = env.step(action)   # info["success"], info["progress"]

The controller defaults to :data:`dostwins.robots.controllers.DEFAULT_CONTROLLER` (``ee_abs``); views are
named as observations and datasets name them (``front``, ``wrist``), and ``image_size``
(:class:`dexvla.data.imagesize.ImageSize`) sets every view's size (default: each camera's own in the scene).

Physics runs at the scene's timestep (500 Hz by default); each ``step`` is one control step of
``1 / task.control_hz`` seconds. ``dostwins.gym`` wraps this class as a ``gymnasium.Env``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize
from dexvla.data.imagesize import image_size as as_image_size

from .assets import REPO_ASSETS
from .robots.controllers import DEFAULT_CONTROLLER, Controller, make_controller
from .robots.drive import JointDrive
from .robots.ik import RobotIK
from .scene.build import Scene
from .scene.spec import load_scene
from .tasks.base import Task, get_task
from .tasks.expert import Expert

if TYPE_CHECKING:  # the renderers (GL, video codecs) load only with a twin that renders
    from .render.twin import TwinRenderer

_CACHED: dict[tuple, TwinEnv] = {}


def update_poses(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Recompute body, geom, site, camera and light poses from the current ``qpos``. ``mj_step`` leaves them as
    they were at the start of its last substep (it computes them before integrating), so without this the images,
    end-effector state and success checks of a step would describe the physics one substep before the state it
    reports, and a recorded state restored later would not render its recorded frame. Touches no integration
    state: the trajectory is the same with or without it."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)


def cached_env(task: str, **kwargs: Any) -> TwinEnv:
    """The process's TwinEnv for these arguments, built once and reused across episodes (worker processes of
    collection and evaluation); other arguments replace it (one twin per process at a time)."""
    key = (task, tuple(sorted(kwargs.items())))
    if key not in _CACHED:
        _CACHED.clear()
        _CACHED[key] = TwinEnv(task, **kwargs)
    return _CACHED[key]


class TwinEnv:
    def __init__(self, task: str | Task, robot: str | None = None, controller: str = DEFAULT_CONTROLLER,
                 views: tuple[str, ...] | None = None, image_size: ImageSize | None = None,
                 render: bool = True, calibration: str | Path | None = None, depth: bool = False,
                 scene: str | Path | None = None, render_mode: str | None = None, render_device: str | None = None):
        self.task: Task = get_task(task)() if isinstance(task, str) else task
        robot = robot or self.task.robots[0]
        if robot not in self.task.robots:
            raise ValueError(f"task {self.task.id!r} runs on {', '.join(self.task.robots)}, not {robot!r}")
        # scene: a variant of the task's scene (a file under assets/scenes/, or a path); default the task's own
        self.scene = Scene(load_scene(REPO_ASSETS / "scenes" / (scene or self.task.scene)), robot=robot,
                           calibration=calibration)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.robot = self.scene.robot
        self.ik = RobotIK(self.robot)
        self.controller: Controller = make_controller(controller, self.scene.binding, self.ik)
        self.drive = JointDrive(self.model, self.scene.binding, self.scene.calibration.delay_s)
        self.substeps = max(1, int(round(1.0 / (self.task.control_hz * self.model.opt.timestep))))
        self.views = self._views(views or self.task.views, as_image_size(image_size))
        # cameras render as the scene says (mesh, splat or hybrid per camera) unless render_mode sets one for all
        self.depth = depth and render
        if render:
            from .render.twin import TwinRenderer
        self.renderer = TwinRenderer(self.scene, {cam: size for cam, size in self.views.values()}, render_mode,
                                     device=render_device, depth=self.depth) if render else None
        self.home_ee = self.ik.forward(self.scene.binding.home)
        hz = self.task.sample_hz
        self._sample_every = max(1, int(round(1.0 / (hz * self.model.opt.timestep)))) if hz else 0
        self._state_size = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        self.last_targets: tuple[np.ndarray, np.ndarray] | None = None
        self.steps = 0
        self.prompt = ""
        self.rng = np.random.default_rng()

    def _views(self, names: tuple[str, ...], size: ImageSize | None) -> dict[str, tuple[str, ImageSize]]:
        """Observation view name -> (model camera, its size)."""
        out = {}
        for v in names:
            cam = self.scene.camera_name(v)
            out[v] = (cam, size or self.scene.cameras[cam])
        return out

    # ---- episode
    def reset(self, seed: int | None = None) -> dict[str, Any]:
        self.rng = np.random.default_rng(seed)
        self.task.vars = {}
        self.task.reset(self, self.rng)
        self.prompt = self.task.prompt(self.rng)
        self.controller.reset(self.data)
        self.drive.reset()
        b = self.scene.binding
        hold = self.data.ctrl[b.arm_actuators].copy(), self.data.ctrl[b.grip_actuators].copy()
        self.drive.run(self.data, *hold, self.substeps)  # let objects settle under the home pose
        update_poses(self.model, self.data)
        self.data.time = 0.0
        self.steps = 0
        self.last_targets = None
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        arm, grip = self.begin_step(action)
        self.drive.issue(arm, grip)
        for n in self.physics_chunks():  # tasks that watch fast events (button taps) sample between chunks
            self.drive.advance(self.data, n)
            update_poses(self.model, self.data)
            if self._sample_every:
                self.task.on_sample(self)
        return self.end_step()

    # the phases of a step, which a batched backend (dostwins.sim) runs around its own physics
    def begin_step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The action as (arm joint targets, gripper controls), kept as ``last_targets``."""
        arm, grip = self.controller.targets(self.data, action)
        self.last_targets = (arm, grip)  # the joint and gripper targets this action became
        return arm, grip

    def physics_chunks(self) -> list[int]:
        """The physics steps of one control step, split where the task samples fast events (``sample_hz``)."""
        chunk = self._sample_every or self.substeps
        return [min(chunk, self.substeps - i) for i in range(0, self.substeps, chunk)]

    def end_step(self, observe: bool = True) -> tuple[dict[str, Any] | None, float, bool, bool, dict[str, Any]]:
        """After the physics of a step (poses updated): the task's bookkeeping, success, the observation (None
        unless ``observe``: a batch draws its worlds' observations itself)."""
        self.steps += 1
        self.task.on_step(self)
        success = bool(self.task.success(self))
        info = {"success": success, "progress": self.task.progress(self), "steps": self.steps}
        truncated = self.steps >= self.task.horizon and not success
        return self.observation() if observe else None, float(success), success, truncated, info

    # ---- observations
    def observation(self, renderer: TwinRenderer | None = None) -> dict[str, Any]:
        """``images`` (view -> uint8 HxWx3), ``state``, ``prompt``; with ``depth``, ``depths`` (view -> float32
        HxW metres along the view axis, 0 where nothing is seen). ``renderer``: another twin's of the same scene
        and views, holding this one's layout (a batch's shared renderer); default this twin's own."""
        r = renderer or self.renderer
        images = {}
        if r is not None:
            images = {v: r.rgb(self.data, cam) for v, (cam, _size) in self.views.items()}
        obs = {"images": images, "state": self.controller.state(self.data), "prompt": self.prompt}
        if self.depth and r is not None:
            obs["depths"] = {v: r.depth(self.data, cam) for v, (cam, _size) in self.views.items()}
        return obs

    def sim_state(self) -> dict[str, Any]:
        """What exact replay needs, for the ``sim`` key of recorded Dexdata lines: MuJoCo's integration
        state (time, qpos, qvel, act, warm start, ctrl, ...), the controller's and drive's carried state,
        and, for reading, joint positions, end-effector poses and object poses."""
        b, m, d = self.scene.binding, self.model, self.data
        full = np.empty(self._state_size)
        mujoco.mj_getState(m, d, full, mujoco.mjtState.mjSTATE_INTEGRATION)
        ee = [np.r_[b.ee_pose(d, i)].tolist() for i in range(len(b.arms))]
        return {"t": round(float(d.time), 6), "qpos": d.qpos.tolist(), "qvel": d.qvel.tolist(), "ctrl": d.ctrl.tolist(),
                "ee": ee, "objects": {n: np.r_[self.scene.object_pose(d, n)].tolist() for n in self.scene.objects},
                "state": full.tolist(), "controller": self.controller.internal_state(),
                "drive": self.drive.internal_state(), "task": self.task.internal_state(), "step": self.steps}

    def set_sim_state(self, s: dict[str, Any]) -> None:
        """Restore a :meth:`sim_state` (after ``reset`` with the episode's seed, which sets the layout's
        model-side changes: colours, lights, moved fixtures)."""
        m, d = self.model, self.data
        full = np.asarray(s["state"], dtype=np.float64)
        if full.size != self._state_size:
            raise ValueError(f"sim state has {full.size} values, this model's integration state {self._state_size}")
        mujoco.mj_setState(m, d, full, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        self.controller.set_internal_state(s.get("controller"))
        self.drive.set_internal_state(s.get("drive", []))
        self.task.set_internal_state(s.get("task"))
        self.steps = int(s.get("step", self.steps))

    def expert(self) -> Expert:
        return self.task.expert(self)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
