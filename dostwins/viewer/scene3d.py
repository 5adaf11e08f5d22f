"""The twin in the browser: one viser node per body (its merged, coloured mesh, :mod:`.meshes`), one gaussian
splat node per scanned body group (``[[splats]]`` of the scene, in body frames), a frustum per camera view with
its current image, and a frame at each arm's tool centre point.

Everything is uploaded once; :meth:`SceneView.update` then sends only poses (bodies whose pose changed, the
moving cameras, the tool frames) and the cameras' new images, in one batch (``server.atomic()``), so a frame of
a 7-DoF arm costs a few hundred bytes plus the images. Node names: ``/twin/body/<body>``,
``/twin/splats/<body>``, ``/twin/camera/<view>``, ``/twin/tool/<arm>``."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from ..geometry import mat_to_quat
from ..scene.cameras import opencv_rotation
from .meshes import body_meshes

if TYPE_CHECKING:
    import viser

    from ..env import TwinEnv

POSE_EPS = 1e-6  # a body whose pose moved less than this (metres / quaternion units) is not re-sent
FRUSTUM_SCALE = 0.12  # metres from a camera frustum's apex to its image


def body_label(model: mujoco.MjModel, b: int) -> str:
    return (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}").replace("/", ":")


class SceneView:
    """``env``'s scene on ``server`` (every client sees the same scene). ``shadows`` off by default: shadow maps
    make a software-rendered browser (headless tests, machines without a GPU) several times slower."""

    def __init__(self, server: viser.ViserServer, env: TwinEnv, splats: bool = True, root: str = "/twin",
                 shadows: bool = False):
        self.server, self.env, self.root = server, env, root
        model = env.model
        self.bodies: dict[int, viser.SceneNodeHandle] = {}
        with server.atomic():
            for b, mesh in body_meshes(model).items():
                self.bodies[b] = server.scene.add_mesh_trimesh(f"{root}/body/{body_label(model, b)}", mesh,
                                                               cast_shadow=shadows, receive_shadow=shadows)
            self.splats: dict[int, viser.SceneNodeHandle] = {}
            if splats:
                self._add_splats()
            self.cameras: dict[str, tuple[int, viser.CameraFrustumHandle]] = {}
            for view, (cam, size) in env.views.items():
                c = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
                h = server.scene.add_camera_frustum(
                    f"{root}/camera/{view}", fov=math.radians(float(model.cam_fovy[c])),
                    aspect=size.width / size.height, scale=FRUSTUM_SCALE, color=(240, 180, 40),
                    thickness=0.004, format="jpeg", jpeg_quality=85)
                self.cameras[view] = (c, h)
            self.tools = [server.scene.add_frame(f"{root}/tool/{a.spec.name or i}", axes_length=0.08,
                                                 axes_radius=0.004)
                          for i, a in enumerate(env.scene.binding.arms)]
        self._sent: dict[int, np.ndarray] = {}
        self.updates = 0
        self.update(None)

    def _add_splats(self) -> None:
        from ..render.twin import scan_splats

        for b, s in scan_splats(self.env.scene):
            self.splats[b] = self.server.scene.add_gaussian_splats(
                f"{self.root}/splats/{body_label(self.env.model, b)}", centers=s.means.astype(np.float32),
                covariances=s.covariances().astype(np.float32), rgbs=np.clip(s.rgb, 0, 1).astype(np.float32),
                opacities=np.asarray(s.opacities, np.float32).reshape(-1, 1))

    def update(self, images: dict[str, np.ndarray] | None) -> None:
        """Send the poses of ``env.data`` (posed: after ``mj_forward`` or a step) and, per view, its image."""
        d = self.env.data
        with self.server.atomic():
            for key, (b, handle) in enumerate([*self.bodies.items(), *self.splats.items()]):
                pose = np.concatenate([d.xpos[b], d.xquat[b]])
                last = self._sent.get(key)
                if last is not None and np.abs(pose - last).max() < POSE_EPS:
                    continue
                self._sent[key] = pose
                handle.position, handle.wxyz = pose[:3], pose[3:]
            for view, (c, h) in self.cameras.items():
                h.position = d.cam_xpos[c].copy()
                h.wxyz = mat_to_quat(opencv_rotation(d, c).T)
                if images is not None and view in images:
                    h.image = images[view]
            for i, a in enumerate(self.env.scene.binding.arms):
                self.tools[i].position = d.site_xpos[a.site].copy()
                self.tools[i].wxyz = mat_to_quat(d.site_xmat[a.site].reshape(3, 3))
        self.updates += 1

    def poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Body label -> (position, wxyz) as the server's scene state holds them (what clients are sent)."""
        return {body_label(self.env.model, b): (np.array(h.position, np.float64), np.array(h.wxyz, np.float64))
                for b, h in self.bodies.items()}

    def robot_bodies(self) -> list[int]:
        """Ids of the bodies of the robot (those with a mesh node)."""
        from ..robots.spec import ROBOT_PREFIX

        return [b for b in self.bodies if body_label(self.env.model, b).startswith(ROBOT_PREFIX.rstrip("/"))]

    def remove(self) -> None:
        """Take the twin's nodes off the scene."""
        with self.server.atomic():
            for h in [*self.bodies.values(), *self.splats.values(), *(h for _c, h in self.cameras.values()),
                      *self.tools]:
                h.remove()

    def set_visible(self, bodies: list[int], visible: bool) -> None:
        with self.server.atomic():
            for b in bodies:
                self.bodies[b].visible = visible
