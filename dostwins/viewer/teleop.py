"""Teleoperation of a scene's twin in the browser: a transform gizmo on the (first) arm's tool centre point
drives the arm through the twin's IK (:class:`dostwins.robots.ik.RobotIK`, targets in the base frame) onto the
``joint`` controller; a button toggles the gripper; Record / Stop writes the steps between them as a Dexdata
episode through the collection's own path (:func:`dostwins.collect.record_step` per step,
:func:`dostwins.collect.commit_episode` and :func:`dostwins.collect.env_dataset_meta`), so a teleoperated
dataset reads, validates and replays like a collected one (the ``sim`` key on every line).

The twin steps at the task's control rate while the viewer runs (physics goes on between gizmo moves)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .scene3d import SceneView
from .scene_env import scene_env
from .widgets import ImagePanel

if TYPE_CHECKING:
    import viser

    from .app import ViewerOptions
    from .worker import Worker

CONTROLLER = "joint"  # what teleoperated episodes record: joint targets + gripper per arm
IK_ITERATIONS = 60


class TeleopPanel:
    def __init__(self, server: viser.ViserServer, worker: Worker, scene: Path, opts: ViewerOptions):
        self.server, self.worker, self.scene_file = server, worker, scene
        self.record_to = Path(opts.record) if opts.record else Path("teleop") / scene.stem
        self.env = scene_env(scene, controller=CONTROLLER, image_size=opts.size)
        self.seed = int(opts.seed)
        self.obs = self.env.reset(self.seed)
        b = self.env.scene.binding
        self.q = b.joint_positions(self.env.data).copy()
        self.grip = np.ones(len(b.arms))
        gui = server.gui
        gui.add_markdown(f"**teleoperation** `{scene.name}`: drag the gizmo at the tool; episodes go to "
                         f"`{self.record_to}`")
        self.grip_button = gui.add_button("Close gripper")
        self.record_button = gui.add_button("Record")
        self.reset_button = gui.add_button("Reset")
        self.status = gui.add_markdown("")
        self.images = ImagePanel(gui)
        self.grip_button.on_click(lambda _e: self.worker.submit(self.toggle_gripper))
        self.record_button.on_click(lambda _e: self.worker.submit(self.toggle_record))
        self.reset_button.on_click(lambda _e: self.worker.submit(self.reset))
        self.scene = SceneView(server, self.env, splats=opts.splats)
        pos, quat = self.tool_world()
        self.gizmo = server.scene.add_transform_controls("/teleop/tool", scale=0.18, position=pos, wxyz=quat)
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self.gizmo.on_update(self._moved)
        self.recording: dict[str, Any] | None = None
        self.written: list[str] = []
        self.ik_error_mm = 0.0
        self._draw()
        self.worker.set_tick(self._tick, 0.0)

    # ---- the arm
    def tool_world(self, arm: int = 0) -> tuple[np.ndarray, np.ndarray]:
        from ..geometry import mat_to_quat

        s = self.env.scene.binding.arms[arm].site
        return self.env.data.site_xpos[s].copy(), mat_to_quat(self.env.data.site_xmat[s].reshape(3, 3))

    def _moved(self, event: Any) -> None:
        self._pending = (np.asarray(event.target.position, np.float64), np.asarray(event.target.wxyz, np.float64))
        self.worker.submit(self._solve)

    def move_tool(self, pos: np.ndarray, wxyz: np.ndarray) -> None:
        """Ask for the tool at world pose (``pos``, ``wxyz``), as the gizmo does (worker thread)."""
        self._pending = (np.asarray(pos, np.float64), np.asarray(wxyz, np.float64))
        self._solve()

    def _solve(self) -> None:
        if self._pending is None:  # an earlier job took the latest pose already
            return
        pos, wxyz = self._pending
        self._pending = None
        b, ik = self.env.scene.binding, self.env.ik
        p, q = b.world_to_base(pos, wxyz)
        targets = ik.forward(self.q)
        targets[0] = (p, q)
        self.q = ik.solve(self.q, targets, iterations=IK_ITERATIONS)
        self.ik_error_mm = 1000 * float(np.linalg.norm(ik.forward(self.q)[0][0] - p))

    def toggle_gripper(self) -> None:
        self.grip[:] = 0.0 if self.grip[0] > 0.5 else 1.0
        self.grip_button.label = "Open gripper" if self.grip[0] < 0.5 else "Close gripper"

    def action(self) -> np.ndarray:
        parts, k = [], 0
        for i, a in enumerate(self.env.scene.binding.arms):
            parts += [self.q[k: k + a.n], [self.grip[i]]]
            k += a.n
        return np.concatenate(parts).astype(np.float64)

    def step(self) -> None:
        from ..collect import record_step

        action = self.action()
        if self.recording is not None:
            for v, enc in self.recording["encoders"].items():
                enc.write(self.obs["images"][v])
            line, (self.obs, *_rest) = record_step(self.env, self.obs, action, record_sim=True)
            self.recording["lines"].append(line)
        else:
            self.obs, *_rest = self.env.step(action)
        self._draw()

    def _tick(self) -> float | None:
        start = time.perf_counter()
        self.step()
        return max(0.0, 1.0 / self.env.task.control_hz - (time.perf_counter() - start))

    def reset(self) -> None:
        if self.recording is not None:
            self.stop_recording()
        self.seed += 1
        self.obs = self.env.reset(self.seed)
        self.q = self.env.scene.binding.joint_positions(self.env.data).copy()
        self.grip[:] = 1.0
        self.grip_button.label = "Close gripper"
        pos, quat = self.tool_world()
        self.gizmo.position, self.gizmo.wxyz = pos, quat
        self._draw()

    # ---- recording
    def toggle_record(self) -> None:
        self.stop_recording() if self.recording is not None else self.start_recording()

    def start_recording(self) -> None:
        from dexvla.data.video import VideoEncoder

        work = tempfile.mkdtemp(prefix="dostwins-teleop-")
        encoders = {v: VideoEncoder(Path(work) / f"{v}.mp4", size.width, size.height, self.env.task.control_hz)
                    for v, (_cam, size) in self.env.views.items()}
        self.recording = {"work": work, "encoders": encoders, "lines": [], "seed": self.seed}
        self.record_button.label = "Stop recording"

    def stop_recording(self) -> str | None:
        """Write what was recorded as the dataset's next episode; its name (None when nothing was recorded)."""
        import shutil

        from dexvla.data.writer import DexdataWriter

        from ..collect import CollectConfig, commit_episode, env_dataset_meta

        rec, self.recording = self.recording, None
        self.record_button.label = "Record"
        if rec is None:
            return None
        try:
            for enc in rec["encoders"].values():
                enc.close()
            if not rec["lines"]:
                return None
            env = self.env
            cfg = CollectConfig(task=env.task.id, robot=env.robot.name, controller=CONTROLLER, views=tuple(env.views),
                                scene=str(self.scene_file))
            meta = env_dataset_meta(env, cfg)
            meta.extra["generator"] = "dostwins view (teleoperation)"
            self.record_to.mkdir(parents=True, exist_ok=True)
            names = {p.stem for p in (self.record_to / "jsonl").glob("ep_*.jsonl")}
            name = next(f"ep_{i:06d}" for i in range(len(names) + 1) if f"ep_{i:06d}" not in names)
            with DexdataWriter(self.record_to, meta) as writer:
                commit_episode(writer, name, {"seed": rec["seed"], "task": env.task.id, "robot": env.robot.name,
                                              "controller": CONTROLLER, "scene": env.scene.spec.name,
                                              "source": "teleoperation"},
                               {v: str(Path(rec["work"]) / f"{v}.mp4") for v in rec["encoders"]}, rec["lines"])
            self.written.append(name)
            return name
        finally:
            shutil.rmtree(rec["work"], ignore_errors=True)

    def _draw(self) -> None:
        self.scene.update(self.obs["images"])
        self.images.show(self.obs["images"])
        rec = "" if self.recording is None else f", **recording** {len(self.recording['lines'])} steps"
        done = f", written: {', '.join(self.written[-3:])}" if self.written else ""
        self.status.content = f"seed {self.seed}, IK error {self.ik_error_mm:.1f} mm{rec}{done}"

    def close(self) -> None:
        self.worker.set_tick(None)
        if self.recording is not None:
            self.stop_recording()
        self.env.close()
