"""SceneSpec -> mujoco.MjSpec -> compiled model, and the per-episode reset (layout and randomization).

Only features MuJoCo Warp also has are used: primitive and (convex) mesh geoms, free/slide/hinge joints,
position actuators, elliptic friction cones, the implicitfast integrator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize

from ..assets import REPO_ASSETS
from ..assets.objects import add_to_body, load_object
from ..geometry import euler_to_quat, quat_mul, quat_to_mat, rotvec_to_quat
from ..robots.binding import RobotBinding
from ..robots.calibration import Calibration
from ..robots.registry import get_robot
from ..robots.spec import ROBOT_PREFIX, RobotSpec, align_for_attach
from .appearance import Appearance, LightScales
from .cameras import apply_camera_calibration, camera_from_calibration, camera_pose
from .paths import find_file, resolve_paths
from .robot_cameras import calibrate_robot_cameras
from .spec import GeomSpec, ObjectSpec, SceneCamera, SceneError, SceneSpec, check_scene

_GEOM = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
         "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
         "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID, "mesh": mujoco.mjtGeom.mjGEOM_MESH}


@dataclass
class ObjectBinding:
    spec: ObjectSpec
    body: int
    qpos: int | None  # address of the free joint's qpos (7 values) or of the fixed body's joint
    dof: int | None
    geoms: np.ndarray
    rest_z: float  # z of the body origin when resting on the table


class Scene:
    """A compiled twin scene. ``reset(data, rng)`` puts the robot home and draws a new layout."""

    def __init__(self, spec: SceneSpec, robot: str | None = None, calibration: str | Path | None = None):
        """``robot`` replaces the scene's robot (the scene's base pose, controller and camera calibrations
        are then left out: they are the scene robot's); ``calibration`` replaces the scene's controller
        calibration file (a relative path: the working directory, then the repository root)."""
        check_scene(spec)
        spec = resolve_paths(spec)  # calibration paths: the scene file's folder, then the repository
        # cameras as calibrated: their files override the scene (size, intrinsics, pose)
        spec = replace(spec, cameras=[camera_from_calibration(c) if c.calibration else c for c in spec.cameras])
        self.spec = spec
        self.robot: RobotSpec = get_robot(robot or spec.robot.name)
        own_robot = robot in (None, spec.robot.name)
        self._robot_cameras = spec.robot.cameras if own_robot else {}
        self._robot_camera_sizes: dict[str, ImageSize] = {}
        self.base_pos, self.base_quat = self._base_pose()
        try:
            mj = self._mjspec()
            self.model = mj.compile()
        except SceneError:  # ours already names the scene and field
            raise
        except (ValueError, TypeError) as e:  # MuJoCo's own message: still say which scene
            raise SceneError(f"{spec.source}: does not compile: {e}") from None
        self.model.vis.quality.offsamples = 0  # multisampling costs ~10x on CPU renderers
        if calibration is not None:
            cal_path = find_file(calibration, Path.cwd(), "calibration argument")
        else:
            cal_path = spec.robot.calibration if own_robot else None
        if cal_path:
            self.calibration = Calibration.load(cal_path, self.robot)
            self.calibration.apply(self.model, self.robot)
        else:  # the model's own values: nothing to write back
            self.calibration = Calibration.read(self.model, self.robot)
        self.binding = RobotBinding(self.model, self.robot, self.base_pos, self.base_quat)
        self.objects = {o.name: self._bind_object(o) for o in spec.objects}
        self._body_names = [self.model.body(i).name for i in range(self.model.nbody)]
        self.cameras = self._camera_list()
        self._nominal = {"cam_pos": self.model.cam_pos.copy(), "cam_quat": self.model.cam_quat.copy(),
                         "light": self.model.light_diffuse.copy(), "rgba": self.model.geom_rgba.copy(),
                         "body_pos": self.model.body_pos.copy(), "body_quat": self.model.body_quat.copy()}
        head = self.model.vis.headlight
        self._scene_lights = (self.model.light_diffuse.copy(), head.ambient.copy(), head.diffuse.copy())
        # the appearance calibration: light scales in the model now (per-episode jitter is relative to them),
        # colour transforms by model camera name for the renderer
        self.appearance: Appearance | None = self._load_appearance()

    # ---------------------------------------------------------------------------------------------- build
    def _base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.spec.robot
        h = self.spec.table.height
        if m.pos is not None and (self.spec.robot.name == self.robot.name):
            pos = np.asarray(m.pos, dtype=np.float64)
        else:
            pos = np.asarray(self.robot.base_offset, dtype=np.float64) + [0, 0, h]
        yaw = m.yaw if (m.yaw is not None and self.spec.robot.name == self.robot.name) else self.robot.base_yaw
        return pos, euler_to_quat([0, 0, yaw])

    def _mjspec(self) -> mujoco.MjSpec:
        s = self.spec
        mj = mujoco.MjSpec()
        mj.modelname = s.name
        o = mj.option
        o.timestep = s.timestep
        o.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        o.impratio = 10.0
        mj.visual.headlight.ambient = s.headlight.ambient
        mj.visual.headlight.diffuse = s.headlight.diffuse
        mj.visual.headlight.specular = s.headlight.specular
        mj.visual.quality.shadowsize = 0
        mj.visual.map.znear = 0.01
        wb = mj.worldbody
        wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05], rgba=s.floor.rgba)
        tx, ty = s.table.size
        wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[tx / 2, ty / 2, 0.025],
                    pos=[0, 0, s.table.height - 0.025], rgba=s.table.rgba, friction=s.table.friction)
        for i, light in enumerate(s.lights):
            wb.add_light(name=f"light{i}", pos=light.pos, dir=light.dir, diffuse=light.diffuse,
                         type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL if light.directional
                         else mujoco.mjtLightType.mjLIGHT_SPOT, castshadow=False)
        robot = self.robot.build()
        align_for_attach(mj, robot)  # the scene's physics options win
        frame = wb.add_frame(pos=self.base_pos, quat=self.base_quat)
        mj.attach(robot, frame=frame, prefix=ROBOT_PREFIX)
        for mount in self.robot.cameras:
            mj.body(ROBOT_PREFIX + mount.body).add_camera(name=ROBOT_PREFIX + mount.name, pos=mount.pos,
                                                          quat=mount.quat, fovy=mount.fovy)
        self._robot_camera_sizes = calibrate_robot_cameras(mj, self.robot, self._robot_cameras,
                                                           self._default_camera_size(), s.source)
        for obj in s.objects:
            self._add_object(mj, obj)
        for cam in s.cameras:
            self._add_camera(mj, cam)
        return mj

    def _add_object(self, mj: mujoco.MjSpec, obj: ObjectSpec) -> None:
        for g in obj.geoms:
            if g.shape == "mesh":
                _mesh_path(g, obj.name, self.spec.source)  # a clear error before anything reads it
        h = self.spec.table.height
        pos = list(obj.pos) + ([] if len(obj.pos) == 3 else [h + _rest_height(obj)])
        parent = mj.worldbody if obj.parent is None else mj.body(obj.parent)
        body = parent.add_body(name=obj.name, pos=pos, quat=euler_to_quat(obj.euler))
        if not obj.fixed:
            body.add_freejoint(name=f"{obj.name}/free")
        elif obj.joint is not None:
            j = obj.joint
            body.add_joint(name=f"{obj.name}/joint", type=mujoco.mjtJoint.mjJNT_SLIDE if j.type == "slide"
                           else mujoco.mjtJoint.mjJNT_HINGE, axis=j.axis, stiffness=j.stiffness,
                           damping=j.damping, springref=j.springref,
                           **({"range": j.range, "limited": mujoco.mjtLimited.mjLIMITED_TRUE} if j.range else {}))
        if obj.asset is not None:  # an imported object: its fragment's geoms and inertial (dostwins.assets.objects)
            add_to_body(mj, body, obj.name, load_object(obj.asset), mass=obj.mass, movable=not obj.fixed,
                        friction=obj.friction, solref=obj.solref)
            return
        volumes = [_volume(g) for g in obj.geoms]
        total = sum(volumes)
        for k, (g, vol) in enumerate(zip(obj.geoms, volumes, strict=True)):
            kw = {}
            if g.shape == "mesh":
                mesh_name = f"{obj.name}/mesh{k}"
                path = str(_mesh_path(g, obj.name, self.spec.source))
                mesh = mj.add_mesh(name=mesh_name, file=path)
                # the inertia of the volume the mass split used: the mesh's own when closed, else its hull's
                mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_EXACT if _mesh_volume(path)[1] \
                    else mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
                kw["meshname"] = mesh_name
            else:
                kw["size"] = (g.size + [0, 0, 0])[:3]
            if obj.mass is not None and not obj.fixed:
                kw["mass"] = obj.mass * (vol / total if total > 0 else 1 / len(obj.geoms))
            if obj.solref is not None:
                kw["solref"] = obj.solref
            body.add_geom(name=g.name and f"{obj.name}/{g.name}" or f"{obj.name}/geom{k}", type=_GEOM[g.shape],
                          pos=g.pos, quat=euler_to_quat(g.euler), rgba=g.rgba,
                          friction=g.friction or obj.friction, condim=6 if not obj.fixed else 3,
                          contype=1 if g.collide else 0, conaffinity=1 if g.collide else 0, **kw)

    def _add_camera(self, mj: mujoco.MjSpec, cam: SceneCamera) -> None:
        parent = mj.worldbody if cam.body is None else mj.body(cam.body)
        if parent is None:
            raise SceneError(f"{self.spec.source}: camera {cam.name!r}: no body {cam.body!r} to mount it on")
        pos, quat = camera_pose(cam)
        c = parent.add_camera(name=cam.name, pos=pos, quat=quat)
        apply_camera_calibration(c, cam)

    def _bind_object(self, obj: ObjectSpec) -> ObjectBinding:
        m = self.model
        b = m.body(obj.name).id
        jnt = m.body_jntadr[b]
        qpos = int(m.jnt_qposadr[jnt]) if jnt >= 0 else None
        dof = int(m.jnt_dofadr[jnt]) if jnt >= 0 else None
        geoms = np.flatnonzero(m.geom_bodyid == b)
        return ObjectBinding(obj, b, qpos, dof, geoms, self.spec.table.height + _rest_height(obj))

    def _load_appearance(self) -> Appearance | None:
        if not self.spec.appearance:
            return None
        a = Appearance.load(self.spec.appearance)
        self.set_light_scales(a.lights, a.source)
        cameras = {}
        for name, transform in a.cameras.items():
            try:
                cameras[self.camera_name(name)] = transform
            except KeyError as e:
                raise SceneError(f"{a.source}: cameras.{name}: {e.args[0]}") from None
        a.cameras = cameras
        return a

    def set_light_scales(self, scales: LightScales, where: str = "light scales") -> None:
        """Light intensities as the scene file's times ``scales`` (an appearance calibration's); resets then jitter
        them as the scene's ``randomize.light`` says. ``where`` names the scales in errors (an unknown light)."""
        diffuse, ambient, head_diffuse = self._scene_lights
        scales.apply(self.model, where, diffuse=diffuse, headlight=(ambient, head_diffuse))
        self._nominal["light"] = self.model.light_diffuse.copy()

    def _default_camera_size(self) -> ImageSize:
        """The render size of a camera that gives none (robot cameras): the first scene camera's."""
        return self.spec.cameras[0].image_size if self.spec.cameras else ImageSize(height=224, width=224)

    def _camera_list(self) -> dict[str, ImageSize]:
        """Every camera the scene renders from (its name in the compiled model), with its size."""
        out = {c.name: c.image_size for c in self.spec.cameras}
        out.update(self._robot_camera_sizes)
        default = self._default_camera_size()
        for i in range(self.model.ncam):
            name = self.model.camera(i).name
            if name not in out:
                out[name] = default
        return out

    def camera_name(self, view: str) -> str:
        """The compiled model's camera of ``view``: a view name (``wrist``, as observations, datasets and
        ``dostwins tasks -v`` call it: the robot's wrist camera) or a camera's own name in the model (``front``,
        ``robot/wrist``)."""
        if view in self.robot.wrist_cameras:
            return ROBOT_PREFIX + self.robot.wrist_cameras[view]
        if view in self.cameras:
            return view
        raise KeyError(f"no view {view!r} in {self.spec.source}: the scene's cameras are "
                       f"{[c.name for c in self.spec.cameras]}, the robot's wrist views "
                       f"{list(self.robot.wrist_cameras)}")

    # ---------------------------------------------------------------------------------------------- reset
    def reset(self, data: mujoco.MjData, rng: np.random.Generator, layout: dict[str, tuple] | None = None) -> None:
        """Robot home, objects at ``layout`` ({name: (x, y, yaw)}) or drawn from their randomize ranges,
        colours, lights and camera poses jittered as the scene says. Deterministic given ``rng``."""
        m = self.model
        mujoco.mj_resetData(m, data)
        m.body_pos[:] = self._nominal["body_pos"]
        m.body_quat[:] = self._nominal["body_quat"]
        self.binding.set_home(data)
        poses = self.sample_layout(rng)
        poses.update(layout or {})
        for name, (x, y, yaw) in poses.items():
            if self.objects[name].spec.fixed:
                self.move_fixed(name, x, y, yaw)
            else:
                self.place(data, name, x, y, yaw)
        self._randomize_looks(rng)
        mujoco.mj_forward(m, data)

    def nominal_data(self) -> mujoco.MjData:
        """A new MjData with the robot home and every object at its nominal pose, no randomization (the
        configuration world-frame scans are captured in). The model is left as it was."""
        m, d = self.model, mujoco.MjData(self.model)
        saved = m.body_pos.copy(), m.body_quat.copy()
        try:
            m.body_pos[:] = self._nominal["body_pos"]
            m.body_quat[:] = self._nominal["body_quat"]
            self.binding.set_home(d)
            for name, ob in self.objects.items():
                if not ob.spec.fixed:
                    self.place(d, name, ob.spec.pos[0], ob.spec.pos[1], ob.spec.euler[2])
            mujoco.mj_forward(m, d)
        finally:
            m.body_pos[:], m.body_quat[:] = saved
        return d

    def sample_layout(self, rng: np.random.Generator, tries: int = 200) -> dict[str, tuple[float, float, float]]:
        """Poses of the objects placed on the table (movable ones, and fixed ones with randomize ranges; not
        attached parts) from their ranges, redrawn until they keep the scene's ``min_separation``."""
        placed = [ob.spec for ob in self.objects.values() if ob.spec.parent is None and (
            not ob.spec.fixed or ob.spec.randomize.xy is not None or ob.spec.randomize.yaw is not None)]
        sep = self.spec.randomize.min_separation
        for _ in range(tries):
            poses = {o.name: self.sample_pose(o, rng) for o in placed}
            xy = np.array([p[:2] for p in poses.values()]).reshape(-1, 2)
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
            if not len(xy) or d.min() >= sep:
                return poses
        raise SceneError(f"{self.spec.source}: no layout keeps objects {sep} m apart in {tries} draws; widen the "
                         f"randomize ranges or lower min_separation")

    def sample_pose(self, o: ObjectSpec, rng: np.random.Generator) -> tuple[float, float, float]:
        x, y = o.pos[0], o.pos[1]
        r = o.randomize
        if r.xy is not None:
            x += rng.uniform(r.xy[0][0], r.xy[1][0])
            y += rng.uniform(r.xy[0][1], r.xy[1][1])
        yaw = o.euler[2] + (rng.uniform(*r.yaw) if r.yaw is not None else 0.0)
        return float(x), float(y), float(yaw)

    def place(self, data: mujoco.MjData, name: str, x: float, y: float, yaw: float, z: float | None = None) -> None:
        ob = self.objects[name]
        if ob.qpos is None or ob.spec.fixed:
            raise ValueError(f"object {name!r} is fixed")
        data.qpos[ob.qpos: ob.qpos + 3] = [x, y, ob.rest_z if z is None else z]
        base = euler_to_quat(ob.spec.euler[:2] + [0.0])
        data.qpos[ob.qpos + 3: ob.qpos + 7] = quat_mul(euler_to_quat([0, 0, yaw]), base)
        data.qvel[ob.dof: ob.dof + 6] = 0

    def move_fixed(self, name: str, x: float, y: float, yaw: float) -> None:
        """Move a fixed body (a basket, a button panel) for this episode: a model change, no joint."""
        ob = self.objects[name]
        self.model.body_pos[ob.body, :2] = [x, y]
        self.model.body_quat[ob.body] = quat_mul(euler_to_quat([0, 0, yaw]),
                                                 euler_to_quat(ob.spec.euler[:2] + [0.0]))

    def _randomize_looks(self, rng: np.random.Generator) -> None:
        m, nom, r = self.model, self._nominal, self.spec.randomize
        m.geom_rgba[:] = nom["rgba"]
        for ob in self.objects.values():
            if ob.spec.randomize.rgba:
                c = ob.spec.randomize.rgba[int(rng.integers(len(ob.spec.randomize.rgba)))]
                m.geom_rgba[ob.geoms] = c
        if r.table_rgba:
            m.geom_rgba[m.geom("table").id] = r.table_rgba[int(rng.integers(len(r.table_rgba)))]
        m.light_diffuse[:] = nom["light"] * (1 + r.light * rng.uniform(-1, 1, (m.nlight, 1)))
        m.cam_pos[:] = nom["cam_pos"]
        m.cam_quat[:] = nom["cam_quat"]
        for name in (c.name for c in self.spec.cameras if c.body is None):
            i = m.camera(name).id
            if r.camera_pos:
                m.cam_pos[i] += rng.normal(0, r.camera_pos, 3)
            if r.camera_rot:
                m.cam_quat[i] = quat_mul(rotvec_to_quat(rng.normal(0, r.camera_rot, 3)), m.cam_quat[i])

    # ---------------------------------------------------------------------------------------------- queries
    def object_pose(self, data: mujoco.MjData, name: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.objects[name].body
        return data.xpos[b].copy(), data.xquat[b].copy()

    def touching(self, data: mujoco.MjData, name: str) -> set[str]:
        """Names of the bodies in contact with object ``name`` now."""
        b = self.objects[name].body
        if data.ncon == 0:
            return set()
        pairs = self.model.geom_bodyid[data.contact.geom[: data.ncon]]  # (ncon, 2) body ids
        others = np.concatenate([pairs[pairs[:, 0] == b, 1], pairs[pairs[:, 1] == b, 0]])
        return {self._body_names[i] for i in set(others.tolist())}

    def held(self, data: mujoco.MjData, name: str) -> bool:
        """Whether the robot touches object ``name``."""
        return any(n.startswith(ROBOT_PREFIX) for n in self.touching(data, name))


def _asset_path(path: str | Path) -> Path:
    """A mesh file: relative to assets/ unless absolute."""
    p = Path(path)
    return p if p.is_absolute() else REPO_ASSETS / p


def _rest_height(o: ObjectSpec) -> float:
    """Height of the body origin above the table when the object rests on it: minus the lowest point of
    its geoms, with the object's and the geoms' orientations applied."""
    R_body = quat_to_mat(euler_to_quat(o.euler[:2] + [0.0]))  # yaw does not change heights
    if o.asset is not None:
        return load_object(o.asset).rest_height(R_body)
    lo = math.inf
    for g in o.geoms:
        R = R_body @ quat_to_mat(euler_to_quat(g.euler))
        z0 = float((R_body @ np.asarray(g.pos, dtype=np.float64))[2])
        lo = min(lo, z0 - _half_height(g, R))
    return -lo if lo < math.inf else 0.0


def _half_height(g: GeomSpec, R: np.ndarray) -> float:
    """How far a geom reaches below its centre, oriented by R (columns: its axes in the world)."""
    s, zc = g.size, R[2]  # zc[i]: world z of the geom's axis i
    if g.shape == "box":
        return float(sum(abs(zc[i]) * s[i] for i in range(3)))
    if g.shape == "sphere":
        return float(s[0])
    if g.shape in ("cylinder", "capsule"):
        r, h = s[0], s[1]
        side = r * math.sqrt(max(0.0, 1.0 - zc[2] ** 2))
        return float(abs(zc[2]) * h + (r if g.shape == "capsule" else side))
    if g.shape == "ellipsoid":
        return float(math.sqrt(sum((zc[i] * s[i]) ** 2 for i in range(3))))
    return _mesh_half_height(g, R)


def _mesh_path(g: GeomSpec, obj: str, source: str) -> Path:
    path = _asset_path(g.mesh)
    if not path.is_file():
        raise SceneError(f"{source}: object {obj!r}: no mesh file {path}")
    return path


@lru_cache(maxsize=64)
def _mesh_vertices(path: str) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.load(path, force="mesh").vertices, dtype=np.float64)


def _mesh_half_height(g: GeomSpec, R: np.ndarray) -> float:
    v = _mesh_vertices(str(_asset_path(g.mesh)))
    return float(-(v @ R.T)[:, 2].min())


@lru_cache(maxsize=64)
def _mesh_volume(path: str) -> tuple[float, bool]:
    """(volume, closed) of a mesh file: the enclosed volume of a watertight mesh, else its convex hull's."""
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    if mesh.is_watertight and mesh.volume > 0:
        return float(mesh.volume), True
    return float(mesh.convex_hull.volume), False


def _volume(g: GeomSpec) -> float:
    """The geom's volume, by which an object's mass is split between its geoms."""
    s = g.size
    if g.shape == "box":
        return 8 * s[0] * s[1] * s[2]
    if g.shape == "sphere":
        return 4 / 3 * math.pi * s[0] ** 3
    if g.shape == "cylinder":
        return math.pi * s[0] ** 2 * 2 * s[1]
    if g.shape == "capsule":
        return math.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * math.pi * s[0] ** 3
    if g.shape == "ellipsoid":
        return 4 / 3 * math.pi * s[0] * s[1] * s[2]
    return _mesh_volume(str(_asset_path(g.mesh)))[0]
