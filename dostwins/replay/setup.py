"""The twin an episode is replayed in, and the checks that it fits the recording before anything runs.

What the twin is built with comes from the recording, each overridable:

- robot: ``meta.json`` ``robot`` (else the episode's record, else ``collect.robot``);
- task: the episode's record ``task`` (or ``collect.task``) when it names a twin task (success is then judged
  in the replay); otherwise a task-less twin of the scene (:class:`ReplayTask`: no success, no prompt);
- scene: ``--scene``, else the one the episode was collected in (``collect.scene_file``, else the task's);
- controller: the one the episode was recorded with (record ``controller``, else ``collect.controller``);
  a recording that names none (a real robot's log) runs on the ``joint`` controller when ``meta.json``
  ``action_names`` name the arm joints (commanded joint targets) and gripper(s), in any order, or on ``ee_abs``
  when they are its ``x y z roll pitch yaw gripper``;
- cameras: the recorded ones (``meta.json`` cameras, by view name), at the size they were recorded;
- controller calibration: ``--calibration`` (a controller calibration TOML), else the scene's.

Every mismatch between episode and twin (robot, task robots, dims and names, camera names and sizes, the size
of the ``sim`` state) is a one-line :class:`ReplayMismatch` naming the field, raised before the replay starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize

from ..assets import REPO_ASSETS, read_toml
from ..robots.calibration import TOP_FIELDS as CONTROLLER_CALIBRATION_FIELDS
from ..robots.controllers import EE_NAMES, CONTROLLERS
from ..robots.registry import get_robot
from ..robots.spec import ROBOT_PREFIX
from ..scene.spec import SceneError, load_scene
from ..tasks.base import Task, get_task, task_ids
from .episode import RecordedEpisode
from .options import ReplayOptions

if TYPE_CHECKING:
    from ..env import TwinEnv

class ReplayMismatch(ValueError):
    """The episode and the twin do not fit: one line naming the field at fault."""


class ReplayTask(Task):
    """A twin of a scene without a task (a real robot's recording): the scene's reset, no success."""

    id = "replay"
    scene = ""
    prompts = ("",)

    def success(self, env: TwinEnv) -> bool:
        return False


@dataclass
class Twin:
    """A twin built for one episode, with how the recording's dims map onto it."""

    env: TwinEnv
    task: str | None  # the twin task judging success; None: none (a task-less replay)
    scene_file: Path
    controller: str
    seed: int | None  # the episode's reset seed (None: none recorded; the scene is reset with 0)
    action_order: np.ndarray  # recorded action dims in the controller's order
    joint_dims: np.ndarray | None  # recorded state dims holding the arm joints (twin order); None: not recorded
    gripper_dims: np.ndarray  # recorded state dims of each arm's gripper
    ee_dims: np.ndarray | None  # recorded state dims of x..yaw per arm (end-effector states); None: not recorded
    calibration: str | None
    pix_fmts: dict[str, str] = field(default_factory=dict)  # per camera, its recorded video's pixel format
    notes: list[str] = field(default_factory=list)

    @property
    def arms(self) -> list[str]:
        return [a.spec.name for a in self.env.scene.binding.arms]


def _pick(*values: Any) -> Any:
    return next((v for v in values if v not in (None, "")), None)


def scene_path(name: str) -> Path:
    """A scene named as ``--scene`` takes it: a file under assets/scenes/ (with or without .toml) or a path."""
    p = Path(name)
    for cand in ([p] if p.suffix else []) + [REPO_ASSETS / "scenes" / p, REPO_ASSETS / "scenes" / f"{name}.toml"]:
        if cand.is_file():
            return cand.absolute()
    raise FileNotFoundError(f"{name}: no such scene (a path, or a name under {REPO_ASSETS / 'scenes'})")


def _controller_calibration(files: tuple[str, ...]) -> str | None:
    """The one controller calibration file among ``files`` (others are refused, naming the file)."""
    found = []
    for f in files:
        path = Path(f)
        data = read_toml(path, FileNotFoundError if not path.exists() else ValueError, "calibration file")
        if not data or not set(data) <= set(CONTROLLER_CALIBRATION_FIELDS):
            raise ValueError(f"{path}: not a controller calibration (its fields are "
                             f"{', '.join(CONTROLLER_CALIBRATION_FIELDS)}); camera calibrations are named by the "
                             f"scene's cameras: give the calibrated scene with --scene")
        found.append(str(path.absolute()))
    if len(found) > 1:
        raise ValueError(f"--calibration: {len(found)} controller calibrations given ({', '.join(files)}); a twin "
                         f"has one")
    return found[0] if found else None


def _task(rec: RecordedEpisode, robot: str) -> tuple[type[Task] | None, str | None]:
    """(the twin task class, a note) for the recording's task name."""
    name = _pick(rec.record.get("task"), rec.collect.get("task"))
    if name is None:
        return None, "the episode names no task: success is not judged"
    if name not in task_ids():
        return None, f"task {name!r} is not a twin task: success is not judged"
    cls = get_task(name)
    if robot not in cls.robots:
        raise ReplayMismatch(f"{rec.root / 'meta.json'}: robot {robot!r}: task {name!r} runs on "
                             f"{', '.join(cls.robots)}")
    return cls, None


def _task_instance(cls: type[Task] | None, rec: RecordedEpisode, robot: str, scene: Path,
                   views: tuple[str, ...]) -> Task:
    """The task the twin runs: the recording's (at the recording's rate, if another) or a task-less one."""
    fps = float(rec.meta.fps)
    n = rec.steps
    if cls is None:
        attrs = {"scene": str(scene), "robots": (robot,), "views": views, "control_hz": fps, "horizon": n}
        return type("ReplayTask", (ReplayTask,), attrs)()
    if cls.control_hz != fps or cls.horizon < n:
        return type(cls.__name__, (cls,), {"control_hz": fps, "horizon": max(cls.horizon, n)})()
    return cls()


def _names_map(recorded: list[str] | None, want: list[list[str]]) -> np.ndarray | None:
    """Indices into ``recorded`` of each wanted dim (each given by its accepted names); None if any is missing."""
    if recorded is None:
        return None
    out = []
    for names in want:
        hit = [i for i, n in enumerate(recorded) if n in names]
        if len(hit) != 1:
            return None
        out.append(hit[0])
    return np.asarray(out, dtype=np.int64)


def joint_names(env: TwinEnv) -> list[list[str]]:
    """Accepted names of each dim of the ``joint`` controller (per arm its joints, then its gripper): the
    controller's own (``joint1``, ``left/waist``, ``gripper``), the robot model's (``vx300s_left/waist``) and the
    scene's (``robot/joint1``)."""
    from ..robots.controllers import JointPositionController

    b = env.scene.binding
    names = JointPositionController(b, env.ik).action_names()
    out, k = [], 0
    for a in b.arms:
        for j in a.spec.joints:
            out.append(list(dict.fromkeys([names[k], j, ROBOT_PREFIX + j])))
            k += 1
        out.append([names[k]])
        k += 1
    return out


def arm_joint_names(env: TwinEnv) -> list[str]:
    """The arm joints' names as the report and the rerun recording label them (the ``joint`` controller's own,
    without the grippers)."""
    return [n[0] for n in joint_names(env) if not n[0].endswith("gripper")]


def _views(rec: RecordedEpisode, scene: Path, robot: str) -> tuple[str, ...]:
    spec = load_scene(scene)
    r = get_robot(robot)
    known = [c.name for c in spec.cameras] + list(r.wrist_cameras) + \
        [ROBOT_PREFIX + n for n in r.wrist_cameras.values()]
    for i, cam in enumerate(rec.meta.cameras):
        if cam.name not in known:
            raise ReplayMismatch(f"{rec.root / 'meta.json'}: cameras[{i}] {cam.name!r}: no such view in {scene} "
                                 f"(its views: {', '.join(dict.fromkeys(known))})")
    return tuple(c.name for c in rec.meta.cameras)


def build_twin(rec: RecordedEpisode, opts: ReplayOptions) -> Twin:
    """The twin for ``rec`` (raises :class:`ReplayMismatch` naming the field when they do not fit)."""
    from ..env import TwinEnv

    meta_file = rec.root / "meta.json"
    robot = _pick(rec.meta.robot, rec.record.get("robot"), rec.collect.get("robot"))
    if robot is None:
        raise ReplayMismatch(f"{meta_file}: robot: not set (the recording must name its robot)")
    for where, other in ((f"{rec.root / 'episodes.jsonl'}: {rec.name}", rec.record.get("robot")),
                         (f"{meta_file}: collect", rec.collect.get("robot"))):
        if other not in (None, robot):
            raise ReplayMismatch(f"{where}: robot {other!r}, but meta.json's robot is {robot!r}")
    try:
        get_robot(robot)
    except KeyError as e:
        raise ReplayMismatch(f"{meta_file}: robot: {e.args[0]}") from None
    task_cls, note = _task(rec, robot)
    notes = [note] if note else []
    recorded_scene = rec.collect.get("scene_file")
    if opts.scene is not None:
        scene = scene_path(opts.scene)
    elif recorded_scene:
        scene = scene_path(recorded_scene)
    elif task_cls is not None:
        scene = scene_path(task_cls.scene)
    else:
        raise ReplayMismatch(f"{meta_file}: no twin task or scene recorded: give the cell's scene with --scene")
    spec = load_scene(scene)
    if opts.scene is not None and spec.robot.name != robot and rec.record.get("scene") != spec.name:
        raise ReplayMismatch(f"{meta_file}: robot {robot!r}: the scene {scene} holds {spec.robot.name!r}")
    views = _views(rec, scene, robot)
    controller = _pick(rec.record.get("controller"), rec.collect.get("controller"))
    if controller is not None and controller not in CONTROLLERS:
        raise ReplayMismatch(f"{meta_file}: controller {controller!r} is not one of {', '.join(CONTROLLERS)}")
    size = rec.collect.get("image_size")
    image_size = ImageSize.from_wh(size) if size else None
    if opts.mode == "actions" and not rec.action_stored:
        notes.append("no stored actions: the next recorded state is each step's target (Dexdata's rule)")
    task = _task_instance(task_cls, rec, robot, scene, views)
    render_mode = opts.render_mode or rec.collect.get("render_mode")
    calibration = _controller_calibration(opts.calibration)
    try:
        env = TwinEnv(task, robot=robot, controller=controller or "joint", views=views, image_size=image_size,
                      render=opts.render, calibration=calibration, scene=str(scene), render_mode=render_mode)
    except SceneError:
        raise
    except KeyError as e:
        raise ReplayMismatch(f"{scene}: {e.args[0] if e.args else e}") from None
    try:
        twin = _fit(rec, env, task_cls, scene, controller, calibration, notes)
    except Exception:
        env.close()
        raise
    return twin


def _fit(rec: RecordedEpisode, env: TwinEnv, task_cls: type[Task] | None, scene: Path, controller: str | None,
         calibration: str | None, notes: list[str]) -> Twin:
    """Map the recording's dims onto ``env`` and check what must agree."""
    from ..robots.controllers import make_controller

    meta, meta_file = rec.meta, rec.root / "meta.json"
    for i, cam in enumerate(meta.cameras):
        size = env.views[cam.name][1]
        if size != cam.size:
            raise ReplayMismatch(f"{meta_file}: cameras[{i}] {cam.name!r}: recorded at {cam.size}, the twin renders "
                                 f"it at {size} ({scene}: give the camera the recorded size or its calibration)")
    per_dim = joint_names(env)
    grip_at = {sum(a.n + 1 for a in env.scene.binding.arms[: i + 1]) - 1 for i in range(len(env.scene.binding.arms))}
    joints = [n for k, n in enumerate(per_dim) if k not in grip_at]
    grippers = [n for k, n in enumerate(per_dim) if k in grip_at]
    state_names, action_names = meta.state_names, meta.action_names
    if state_names is not None and len(state_names) != rec.state.shape[1]:
        raise ReplayMismatch(f"{meta_file}: state_names: {len(state_names)} names, the episode's states have "
                             f"{rec.state.shape[1]} values")
    if controller is None:  # a recording from outside the twin: joint targets (or absolute tool poses) by name
        order = _names_map(action_names, per_dim)
        if order is not None:
            controller = "joint"
        else:
            ee = make_controller("ee_abs", env.scene.binding, env.ik).action_names()
            if action_names == ee:
                controller, order = "ee_abs", np.arange(len(ee))
            else:
                raise ReplayMismatch(
                    f"{meta_file}: action_names {action_names}: neither the joints of {env.robot.name} "
                    f"({', '.join(n[0] for n in per_dim)}, any order: commanded joint targets) nor "
                    f"{', '.join(ee)} (tool poses)")
        env.controller = make_controller(controller, env.scene.binding, env.ik)
    else:
        want = env.controller.action_names()
        if action_names is not None and action_names != want:
            raise ReplayMismatch(f"{meta_file}: action_names {action_names} are not the {controller} controller's "
                                 f"on {env.robot.name} ({want})")
        order = np.arange(len(want))
    if rec.action.shape[1] != env.controller.action_dim:
        raise ReplayMismatch(f"{meta_file}: action_dim: the episode's actions have {rec.action.shape[1]} values, the "
                             f"twin's {controller} controller takes {env.controller.action_dim}")
    joint_dims = _names_map(state_names, joints)
    gripper_dims = _names_map(state_names, grippers)
    arms = len(env.scene.binding.arms)
    ee_names = [[(n if a.spec.name == "arm" else f"{a.spec.name}/{n}")] for a in env.scene.binding.arms
                for n in EE_NAMES]
    ee_dims = _names_map(state_names, ee_names)
    if gripper_dims is None:
        raise ReplayMismatch(f"{meta_file}: state_names {state_names}: no gripper value per arm "
                             f"({', '.join(g[0] for g in grippers)})")
    if rec.has_sim:
        _check_sim(rec, env)
    elif joint_dims is None and ee_dims is None:
        raise ReplayMismatch(f"{meta_file}: state_names {state_names}: neither the arm joints of {env.robot.name} "
                             f"({', '.join(n[0] for n in joints)}) nor tool poses ({', '.join(EE_NAMES)}), and no "
                             f"'sim' key: nothing to compare the twin's motion with")
    elif joint_dims is None:
        notes.append("the states are tool poses and there is no 'sim' key: joints are not compared")
    pix_fmts = _check_videos(rec)
    seed = rec.record.get("seed")
    if seed is None:
        notes.append("no reset seed recorded: the scene's layout is drawn with seed 0")
    return Twin(env=env, task=task_cls.id if task_cls else None, scene_file=scene, controller=controller,
                seed=None if seed is None else int(seed), action_order=order, joint_dims=joint_dims,
                gripper_dims=gripper_dims, ee_dims=None if ee_dims is None else ee_dims.reshape(arms, 6),
                calibration=calibration, pix_fmts=pix_fmts, notes=notes)


def _check_videos(rec: RecordedEpisode) -> dict[str, str]:
    """Each recorded camera's video holds the size meta.json says (and enough frames); returns their pixel formats
    ('' for still images)."""
    from dexvla.data.paths import VIDEO_DIR
    from dexvla.data.video import probe

    table = rec.reader.table(rec.index)
    out = {}
    for i, cam in enumerate(rec.meta.cameras):
        col = table.media.get(cam.key)
        if col is None:
            raise ReplayMismatch(f"{rec.jsonl}:1: no {cam.key!r} (meta.json cameras[{i}] {cam.name!r})")
        if col.kind != "video":
            out[cam.name] = ""
            continue
        for u, url in enumerate(col.urls):
            path = rec.root / VIDEO_DIR / url
            try:
                info = probe(path)
            except FileNotFoundError:
                raise ReplayMismatch(f"{path}: missing (camera {cam.name!r} of {rec.jsonl.name})") from None
            if (info["width"], info["height"]) != (cam.width, cam.height):
                raise ReplayMismatch(f"{path}: {info['width']}x{info['height']} frames, meta.json cameras[{i}] "
                                     f"{cam.name!r} says {cam.size}")
            last = int(col.frame_idx[col.url_index == u].max())
            if last >= info["frames"]:
                raise ReplayMismatch(f"{path}: {info['frames']} frames, {rec.jsonl.name} uses frame {last}")
            out.setdefault(cam.name, info["pix_fmt"])
    return out


def _check_sim(rec: RecordedEpisode, env: TwinEnv) -> None:
    size = mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION)
    sim = rec.sim[0]
    assert sim is not None
    for key, want in (("state", size), ("qpos", env.model.nq)):
        got = sim.get(key)
        if not isinstance(got, list):
            raise ReplayMismatch(f"{rec.jsonl}:1: sim.{key}: missing or not a list")
        if len(got) != want:
            raise ReplayMismatch(f"{rec.jsonl}:1: sim.{key} has {len(got)} values, this twin's has {want} (the "
                                 f"scene or robot differs from the recording's)")
    objects = sim.get("objects") or {}
    missing = sorted(set(objects) - set(env.scene.objects))
    if missing:
        raise ReplayMismatch(f"{rec.jsonl}:1: sim.objects {missing}: not in the twin's scene "
                             f"({', '.join(env.scene.objects) or 'no objects'})")
