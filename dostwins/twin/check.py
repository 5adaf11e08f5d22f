"""``dostwins twin check``: does a twin scene build, render and move, and what is it missing?

In order: the scene loads and compiles (else an error: the twin is unusable); every camera renders (the scene's and
the robot's, each in its own mode) to ``OUT/cameras/<camera>.png``, with the share of pixels showing the robot; the
robot at home touches nothing but itself (else an error); each arm joint sweeps from home to its limits (the free
interval and what it first touches: dostwins.twin.motion); the tool's reach over the table top and above each
object. Then what is missing, each a warning with the command that fixes it: no controller calibration, cameras
without a calibration file (or without a calibrated pose), objects without collision hulls (or colliding as a mesh's
convex hull), no scan splats or background, no appearance calibration, a camera that does not see the robot.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..robots.spec import ROBOT_PREFIX
from ..scene.build import Scene
from ..scene.cameras import read_camera_calibration
from ..scene.paths import resolve_paths
from ..scene.spec import SceneError, SceneSpec, load_scene
from .motion import REACH_HEIGHT, Reach, Sweep, home_contacts, sweep_joints, table_reach

MIN_ROBOT_PIXELS = 0.005  # a fixed camera that shows the robot on less than this share of its pixels: a warning


@dataclass
class Finding:
    what: str
    fix: str


@dataclass
class CameraShot:
    name: str  # the model's camera name
    view: str  # as views name it (wrist) or the model's name
    size: str
    mode: str
    image: np.ndarray | None
    robot_share: float
    calibration: str | None
    png: Path | None = None


@dataclass
class CheckReport:
    path: Path
    name: str = ""
    robot: str = ""
    errors: list[str] = field(default_factory=list)
    warnings: list[Finding] = field(default_factory=list)
    parts: list[tuple[str, str]] = field(default_factory=list)  # (part, where it comes from)
    cameras: list[CameraShot] = field(default_factory=list)
    sweeps: list[Sweep] = field(default_factory=list)
    reach: Reach | None = None
    home: list[str] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        return not self.errors


def _views(scene: Scene) -> dict[str, str]:
    """Model camera name -> the name a scene file and views use (``wrist`` for ``robot/wrist``)."""
    inverse = {ROBOT_PREFIX + cam: view for view, cam in scene.robot.wrist_cameras.items()}
    return {c: inverse.get(c, c[len(ROBOT_PREFIX):] if c.startswith(ROBOT_PREFIX) else c) for c in scene.cameras}


def _robot_camera_calibration(scene: Scene, model_name: str, view: str) -> tuple[str | None, dict]:
    """The calibration file of a robot camera and its fields (None, {} when the scene gives none)."""
    bare = model_name[len(ROBOT_PREFIX):]
    for key, rc in scene.spec.robot.cameras.items():
        if key in (view, bare) and rc.calibration:
            return rc.calibration, read_camera_calibration(Path(rc.calibration), model_name)
    return None, {}


def check_twin(path: Path, out: Path, say: Callable[[str], None] = print) -> CheckReport:
    """Check the scene file ``path``, writing camera PNGs under ``out``; ``say`` gets each printed line."""
    rep = CheckReport(path=path)
    try:
        spec = load_scene(path)
        scene = Scene(spec)
    except (SceneError, KeyError, ValueError, FileNotFoundError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        rep.errors.append(f"does not build: {msg}")
        say(f"twin check {path}: does not build: {msg}")
        return rep
    named = resolve_paths(spec)  # the files the scene names (scene.spec has its cameras' files applied, not named)
    s = scene.spec
    rep.name, rep.robot = s.name, scene.robot.name
    n = lambda k, what: f"{k} {what}" + ("s" if k != 1 else "")  # noqa: E731
    say(f"twin check {s.name} ({path}): builds: {scene.robot.name}, {n(len(s.objects), 'object')}, "
        f"{n(len(scene.cameras), 'camera')}, {n(len(s.splats), 'splat group')}, {scene.model.ngeom} geoms")
    _parts(rep, scene, named)
    _render(rep, scene, named, out, say)
    rep.home = home_contacts(scene)
    for line in rep.home:
        rep.errors.append(f"{line}: move it (objects: their pos in the scene; the robot: [robot] pos)")
    rep.sweeps = sweep_joints(scene)
    say(f"  joints: {len(rep.sweeps)} swept from home to their limits "
        f"({sum(w.whole for w in rep.sweeps)} free over the whole range)")
    for w in rep.sweeps:
        say(f"    {w.joint:<24} limits [{w.limits[0]:+.2f}, {w.limits[1]:+.2f}] rad, free [{w.free[0]:+.2f}, "
            f"{w.free[1]:+.2f}]" + (f": {'; '.join(w.hits)}" if w.hits else ""))
    rep.reach = r = table_reach(scene)
    say(f"  reach: {int(r.reached.sum())}/{len(r.reached)} points of the table top (tool as at home, "
        f"{REACH_HEIGHT * 100:g} cm above it, within 1 cm)"
        + (f"; objects: {', '.join(f'{k} ' + ('reachable' if v else 'OUT OF REACH') for k, v in r.objects.items())}"
           if r.objects else ""))
    for k, v in r.objects.items():
        if not v:
            rep.warnings.append(Finding(f"object {k} is out of the robot's reach at its position",
                                         f"move it nearer the robot (pos in {path}, or twin new --objects "
                                         f"{k}=ASSET@X,Y --force)"))
    _missing(rep, scene, named, path)
    if rep.warnings:
        say(f"warnings ({len(rep.warnings)}):")
        for w in rep.warnings:
            say(f"  - {w.what}\n      fix: {w.fix}")
    for e in rep.errors:
        say(f"error: {e}")
    return rep


def _parts(rep: CheckReport, scene: Scene, s: SceneSpec) -> None:
    rep.parts.append(("robot", f"{scene.robot.name} ({scene.robot.source})"))
    rep.parts.append(("controller calibration", s.robot.calibration or "none (the model's nominal drive)"))
    for o in s.objects:
        ob = scene.objects[o.name]
        hulls = int(((scene.model.geom_contype[ob.geoms] != 0) | (scene.model.geom_conaffinity[ob.geoms] != 0)).sum())
        src = f"asset {o.asset}" if o.asset else ", ".join(g.mesh or g.shape for g in o.geoms)
        rep.parts.append((f"object {o.name}", f"{src}; {hulls} collision geoms; at {o.pos}"))
    for c in s.cameras:
        rep.parts.append((f"camera {c.name}", f"{c.calibration or 'nominal (no calibration file)'}; {c.mode}"))
    for key, rc in s.robot.cameras.items():
        rep.parts.append((f"robot camera {key}", rc.calibration or "inline fields"))
    groups = {sp.body for sp in s.splats}
    rep.parts.append(("splats", f"{len(s.splats)} groups ({', '.join(sorted(groups))})" if s.splats else "none"))
    rep.parts.append(("appearance", s.appearance or "none"))


def _render(rep: CheckReport, scene: Scene, named: SceneSpec, out: Path, say: Callable[[str], None]) -> None:
    from PIL import Image

    from ..render.twin import TwinRenderer

    views = _views(scene)
    data = scene.nominal_data()
    renderer = TwinRenderer(scene, dict(scene.cameras))
    robot_geoms = np.array([scene.model.body(b).name.startswith(ROBOT_PREFIX) for b in
                            scene.model.geom_bodyid])
    folder = out / "cameras"
    folder.mkdir(parents=True, exist_ok=True)
    try:
        for cam, size in scene.cameras.items():
            img = renderer.rgb(data, cam)
            seg = renderer.segmentation(data, cam)
            share = float(np.mean((seg >= 0) & robot_geoms[np.clip(seg, 0, None)]))
            calib = next((c.calibration for c in named.cameras if c.name == cam), None) if not \
                cam.startswith(ROBOT_PREFIX) else _robot_camera_calibration(scene, cam, views[cam])[0]
            png = folder / (cam.replace("/", "_") + ".png")
            Image.fromarray(img).save(png)
            shot = CameraShot(cam, views[cam], str(size), renderer.modes[cam], img, share, calib, png)
            rep.cameras.append(shot)
            say(f"  camera {views[cam]}" + (f" ({cam})" if cam != views[cam] else "") + f": {size} "
                f"{shot.mode} -> {png} (robot on {share:.1%} of the pixels)")
            if float(img.std()) < 1.0:
                rep.warnings.append(Finding(f"camera {views[cam]} renders a uniform image (it sees nothing)",
                                             "check its pose (its calibration file's pos/quat are in the scene's "
                                             "world frame)"))
            elif not cam.startswith(ROBOT_PREFIX) and share < MIN_ROBOT_PIXELS:
                rep.warnings.append(Finding(f"camera {views[cam]} does not see the robot ({share:.1%} of its "
                                             f"pixels)", "check its pose: calibrated with --scene of this twin?"))
    finally:
        renderer.close()
    if not scene.cameras:
        rep.warnings.append(Finding("no cameras: nothing to render policies' views from",
                                     "add one: dostwins twin new ... --cameras front.toml --force"))


def _missing(rep: CheckReport, scene: Scene, s: SceneSpec, path: Path) -> None:
    robot, name = scene.robot.name, s.name
    cal_dir = f"calibration/{name}"
    add = lambda what, fix: rep.warnings.append(Finding(what, fix))  # noqa: E731
    if not s.robot.calibration:
        add("no controller calibration: the drive is the robot model's nominal one",
            f"dostwins excite --robot {robot} --scene {path} --out traj.csv (play it on the robot, log it), then "
            f"dostwins calibrate controller log.csv --robot {robot} --scene {path} --out {cal_dir}/{robot}.toml; "
            f"name it: [robot] calibration = \"{cal_dir}/{robot}.toml\" (or twin new ... --calibration FILE --force)")
    views = _views(scene)
    for cam in scene.cameras:
        view = views[cam]
        if cam.startswith(ROBOT_PREFIX):
            file, fields = _robot_camera_calibration(scene, cam, view)
            inline = s.robot.cameras.get(view) or s.robot.cameras.get(cam[len(ROBOT_PREFIX):])
            fix = (f"dostwins calibrate camera PICTURES --robot-states states.csv --scene {path} --camera {view} "
                   f"--out {cal_dir}/{view}.toml; name it: [robot.cameras.{view}] calibration = "
                   f"\"{cal_dir}/{view}.toml\" (or twin new ... --cameras {cal_dir}/{view}.toml --force)")
            if file is None and inline is None:
                add(f"camera {view} ({cam}, carried by {robot}) is uncalibrated: the model's nominal intrinsics "
                    f"and mount", fix)
            elif file is not None and "pos" not in fields:
                add(f"camera {view}: {file} has intrinsics only: its mount on the robot is the model's nominal one",
                    fix + " (with --robot-states: hand-eye)")
        else:
            c = next(c for c in s.cameras if c.name == cam)
            if not c.calibration:
                add(f"camera {view} is uncalibrated: nominal pose and field of view from the scene file",
                    f"dostwins calibrate camera PICTURES --robot-states states.csv --scene {path} --camera {view} "
                    f"--out {cal_dir}/{view}.toml; name it: [[cameras]] calibration = \"{cal_dir}/{view}.toml\" "
                    f"(or twin new ... --cameras {cal_dir}/{view}.toml --force)")
    m = scene.model
    for o in s.objects:
        ob = scene.objects[o.name]
        colliding = ob.geoms[(m.geom_contype[ob.geoms] != 0) | (m.geom_conaffinity[ob.geoms] != 0)]
        if not len(colliding):
            add(f"object {o.name} has no collision geometry: the robot and the table pass through it",
                f"dostwins asset import MESH --name {o.name} (convex hulls), then [[objects]] asset = \"{o.name}\"")
        elif o.asset is None and any(g.shape == "mesh" for g in o.geoms):
            add(f"object {o.name} collides as its mesh's convex hull (a concave shape's hollows are filled)",
                f"dostwins asset import {next(g.mesh for g in o.geoms if g.shape == 'mesh')} --name {o.name} "
                f"(CoACD hulls), then [[objects]] asset = \"{o.name}\"")
    backgrounds = [c.name for c in s.cameras if c.background]
    if not s.splats and not backgrounds:
        add("no scan splats and no background photo: every camera renders the meshes of the scene file "
            "(no real cell behind the robot)",
            f"scan the cell (3DGS .ply), then dostwins twin new {name} --robot {robot} --scan SCAN.ply ... --force "
            f"(or dostwins splat import SCAN.ply --scene {path} --out DIR and paste DIR/splats.toml)")
    elif not any(sp.body == "world" for sp in s.splats) and not backgrounds:
        add("no background: the scan's splats hold no world (background) group and no camera has a background "
            "photo", "rescan with the cell around the robot, or give a world camera background = \"PHOTO.png\"")
    if s.splats:
        mesh_only = [c.name for c in s.cameras if c.mode == "mesh"]
        if mesh_only:
            add(f"cameras {', '.join(mesh_only)} render in mesh mode: the scan's splats are not drawn by them",
                "set mode = \"splat\" (or \"hybrid\") in their [[cameras]] tables")
    if not s.appearance:
        add("no appearance calibration: the twin's colours and lights are the scene file's",
            f"record episodes on the robot, then dostwins calibrate appearance DATASET --scene {path} --out "
            f"{cal_dir}/appearance.toml --lights; name it: appearance = \"{cal_dir}/appearance.toml\" "
            f"(or twin new ... --appearance FILE --force)")

