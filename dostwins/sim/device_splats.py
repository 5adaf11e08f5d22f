"""The ``splat`` and ``hybrid`` policy cameras of every world of a ``mjwarp`` batch, rendered on its device.

    splats = DeviceSplats(physics, renderer, views)  # renderer: the worlds' TwinRenderer, built on the device
    splats.render()                                  # launches (and one count copied back per view)
    splats.images["front"]                           # warp array (nworld, H, W, 3) uint8 on the device

What the host's :class:`~dostwins.render.twin.TwinRenderer` draws for one world at a time, for all worlds in one
pass per camera, from the device's own state: the splat rasterizer (:mod:`dostwins.render.raster`, the renderer's
splats: the scene's scans and the splats made from meshes) posed by every world's bodies (``xpos``/``xquat``),
seen from every world's camera (``cam_xpos``/``cam_xmat``, the model's intrinsics), its made splats lit by every
world's lights (the headlight and the model's lights at ``light_xpos``/``light_xdir`` with each world's colours)
and coloured by every world's geom colours (a scene's colour randomization), composited by depth onto a mesh
layer that MuJoCo Warp's ray tracer draws per world: in ``splat`` mode the scene's planes alone (the floor, which
splats cannot cover), in ``hybrid`` mode every geom of a body without a scan.

Nothing is copied from the host after construction; each camera's render copies one integer back (the number of
(tile, splat) pairs, the size of its sort).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import warp as wp

from ..render.lighting import (KIND_DIRECTIONAL, KIND_POSITIONAL, L_AMB, L_ATT, L_COSCUT, L_DIFF, L_DIR, L_EXP, L_KIND,
                               L_POS, L_SPEC, LIGHT_FIELDS, light_rows)
from ..render.raster import V_CX, V_CY, V_FX, V_FY, V_POS, V_ROT, V_WORLD, vec17, vec21
from .ray_tracing import packed_rgb, render_context

if TYPE_CHECKING:
    from ..render.twin import TwinRenderer
    from .mjwarp import WarpPhysics

NO_MESH = 3e38  # the rasterizer's mesh depth where the mesh layer sees nothing
LIGHT_DIRECTIONAL = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
LIGHT_SPOT = int(mujoco.mjtLightType.mjLIGHT_SPOT)


@wp.kernel
def body_poses(
    # Data in:
    xpos_in: wp.array2d[wp.vec3],
    xquat_in: wp.array2d[wp.quat],
    # Data out:
    poses_out: wp.array2d[wp.transform],
) -> None:
    # MuJoCo's body poses (quaternions w x y z) as the rasterizer's transforms (x y z w)
    w, b = wp.tid()
    q = xquat_in[w, b]
    poses_out[w, b] = wp.transform(xpos_in[w, b], wp.normalize(wp.quat(q[1], q[2], q[3], q[0])))


@wp.kernel
def camera_views(
    # Model:
    cam_fovy: wp.array2d[float],
    cam_sensorsize: wp.array[wp.vec2],
    cam_intrinsic: wp.array2d[wp.vec4],
    # Data in:
    cam_xpos_in: wp.array2d[wp.vec3],
    cam_xmat_in: wp.array2d[wp.mat33],
    cam: int,
    width: int,
    height: int,
    # Data out:
    views_out: wp.array[vec17],
) -> None:
    # one view per world of camera ``cam``: the world-to-camera rotation in OpenCV axes (MuJoCo's camera x, -y, -z
    # as rows), its centre and its pinhole intrinsics at width x height, as scene.cameras.intrinsics_matrix
    w = wp.tid()
    R = cam_xmat_in[w, cam]
    p = cam_xpos_in[w, cam]
    v = vec17()
    for j in range(3):
        v[V_ROT + j] = R[j, 0]
        v[V_ROT + 3 + j] = -R[j, 1]
        v[V_ROT + 6 + j] = -R[j, 2]
        v[V_POS + j] = p[j]
    size = cam_sensorsize[cam]
    W = float(width)
    H = float(height)
    if size[0] > 0.0 and size[1] > 0.0:
        k = cam_intrinsic[w % cam_intrinsic.shape[0], cam]
        v[V_FX] = k[0] * W / size[0]
        v[V_FY] = k[1] * H / size[1]
        v[V_CX] = W / 2.0 - k[2] * W / size[0]
        v[V_CY] = H / 2.0 - k[3] * H / size[1]
    else:
        f = H / (2.0 * wp.tan(wp.radians(cam_fovy[w % cam_fovy.shape[0], cam]) / 2.0))
        v[V_FX] = f
        v[V_FY] = f
        v[V_CX] = W / 2.0
        v[V_CY] = H / 2.0
    v[V_WORLD] = float(w)
    views_out[w] = v


@wp.kernel
def world_lights(
    # Model:
    light_type: wp.array2d[int],
    light_active: wp.array2d[bool],
    light_ambient: wp.array2d[wp.vec3],
    light_diffuse: wp.array2d[wp.vec3],
    light_specular: wp.array2d[wp.vec3],
    light_attenuation: wp.array2d[wp.vec3],
    light_cutoff: wp.array2d[float],
    light_exponent: wp.array2d[float],
    # Data in:
    light_xpos_in: wp.array2d[wp.vec3],
    light_xdir_in: wp.array2d[wp.vec3],
    first: int,
    # Data out:
    rows_out: wp.array2d[vec21],
) -> None:
    # light i of world w as lighting.light_rows writes it, in column first + i (the headlight, when on, is column
    # 0); a light that is off in this world gets no colour (it adds nothing)
    w, i = wp.tid()
    kind = light_type[w % light_type.shape[0], i]
    r = vec21()
    r[L_KIND] = KIND_POSITIONAL
    if kind == LIGHT_DIRECTIONAL:
        r[L_KIND] = KIND_DIRECTIONAL
    p = light_xpos_in[w, i]
    d = wp.normalize(light_xdir_in[w, i])
    amb = light_ambient[w % light_ambient.shape[0], i]
    dif = light_diffuse[w % light_diffuse.shape[0], i]
    spe = light_specular[w % light_specular.shape[0], i]
    att = light_attenuation[w % light_attenuation.shape[0], i]
    if kind == LIGHT_DIRECTIONAL:
        att = wp.vec3(1.0, 0.0, 0.0)
    on = float(0.0)
    if light_active[w % light_active.shape[0], i]:
        on = 1.0
    for j in range(3):
        r[L_POS + j] = p[j]
        r[L_DIR + j] = d[j]
        r[L_AMB + j] = on * amb[j]
        r[L_DIFF + j] = on * dif[j]
        r[L_SPEC + j] = on * spe[j]
        r[L_ATT + j] = att[j]
    r[L_COSCUT] = -1.0
    cut = light_cutoff[w % light_cutoff.shape[0], i]
    if kind == LIGHT_SPOT:
        if cut < 180.0:
            r[L_COSCUT] = wp.cos(wp.radians(cut))
        r[L_EXP] = light_exponent[w % light_exponent.shape[0], i]
    rows_out[w, first + i] = r


@wp.kernel
def vertex_colours(
    # Model:
    geom_rgba: wp.array2d[wp.vec4],
    # Splats:
    vertex_geom: wp.array[int],
    vertex_rgb: wp.array[wp.vec3],
    made_rgba: wp.array[wp.vec4],
    # Data out:
    rgb_out: wp.array2d[wp.vec3],
) -> None:
    # the made splats' lighting vertex colours for each world's geom colours (render.twin.recoloured)
    w, k = wp.tid()
    now = geom_rgba[w % geom_rgba.shape[0], vertex_geom[k]]
    before = made_rgba[k]
    c = vertex_rgb[k]
    out = wp.vec3()
    for j in range(3):
        ratio = float(1.0)
        if before[j] > 1e-6:
            ratio = now[j] / before[j]
        out[j] = wp.clamp(c[j] * ratio, 0.0, 1.0)
    rgb_out[w, k] = out


@wp.kernel
def mesh_layer(
    # Render:
    packed_in: wp.array2d[wp.uint32],
    depth_in: wp.array2d[float],
    rgb_adr: int,
    depth_adr: int,
    # Data out:
    rgb_out: wp.array3d[wp.vec3],
    depth_out: wp.array3d[float],
) -> None:
    # the ray tracer's pixels of one camera as the rasterizer's mesh layer: RGB in [0, 1], z depth (NO_MESH where
    # the ray met nothing)
    w, y, x = wp.tid()
    i = y * rgb_out.shape[2] + x
    rgb_out[w, y, x] = packed_rgb(packed_in[w, rgb_adr + i]) / 255.0
    z = depth_in[w, depth_adr + i]
    if z <= 0.0:
        z = NO_MESH
    depth_out[w, y, x] = z


@wp.kernel
def to_rgb8(
    # Render:
    rgb_in: wp.array3d[wp.vec3],
    # Out:
    rgb_out: wp.array4d[wp.uint8],
) -> None:
    # the rasterizer's float RGB as uint8 (Frames.rgb_uint8's rounding)
    w, y, x = wp.tid()
    c = rgb_in[w, y, x]
    for j in range(3):
        rgb_out[w, y, x, j] = wp.uint8(int(wp.clamp(c[j], 0.0, 1.0) * 255.0 + 0.5))


class DeviceSplats:
    def __init__(self, physics: WarpPhysics, renderer: TwinRenderer, views: dict[str, str]):
        """The views ``views`` (view -> model camera, each in ``splat`` or ``hybrid`` mode in ``renderer``: a
        hybrid camera of a scene without scans renders meshes, :class:`~dostwins.sim.device_cameras.DeviceCameras`
        leaves it out) of every world of ``physics``, drawn as ``renderer`` (a
        :class:`~dostwins.render.twin.TwinRenderer` of the worlds' scene, built on the physics' device) draws one
        world. The made splats' colours scale from the colours the renderer made them with (its scene's model's
        then); the headlight and the global ambient are the model's at construction, the lights' poses, colours and
        on/off each world's at every render."""
        import mujoco_warp as mjw

        self._mjw = mjw
        self.physics = physics
        self.renderer = renderer
        raster = renderer.rasterizer
        if raster is None or raster.device != physics.device:
            raise ValueError("DeviceSplats: the renderer must hold splats on the physics' device "
                             f"({physics.device}), not {None if raster is None else raster.device}")
        m = renderer.model
        n = physics.nworld
        self.views = dict(views)
        wrong = [cam for cam in self.views.values() if renderer.modes.get(cam) not in ("splat", "hybrid")]
        if wrong:
            raise ValueError(f"DeviceSplats: camera {wrong[0]!r} is not a splat or hybrid camera of the renderer "
                             f"({renderer.modes.get(wrong[0], 'not rendered')})")
        self.cameras = {v: m.camera(cam).id for v, cam in self.views.items()}
        self.sizes = {v: renderer.sizes[cam] for v, cam in self.views.items()}
        with wp.ScopedDevice(physics.device):
            self.poses = wp.zeros((n, m.nbody), dtype=wp.transform)
            self.cams = {v: wp.zeros(n, dtype=vec17) for v in self.views}
            self.images = {v: wp.zeros((n, s.height, s.width, 3), dtype=wp.uint8) for v, s in self.sizes.items()}
            rows, self.ambient = light_rows(m)  # the layout of every world's rows: the headlight first when on
            self._head = 1 if m.vis.headlight.active else 0
            first = np.zeros((n, max(self._head + m.nlight, 1), LIGHT_FIELDS), np.float32)
            if self._head:
                first[:, 0] = rows[0]
            elif not m.nlight:  # no light at all: a row that adds nothing (Warp arrays are not empty)
                first[:, 0, L_ATT], first[:, 0, L_COSCUT], first[:, 0, L_KIND] = 1.0, -1.0, KIND_DIRECTIONAL
            self.lights = wp.array(first, dtype=vec21)
            made = renderer.made
            self.vrgb = None
            if made is not None and raster.gouraud:
                self._vgeom = wp.array(made.vertex_geom.astype(np.int32), dtype=int)
                self._vrgb0 = wp.array(np.ascontiguousarray(made.gouraud.rgb, np.float32), dtype=wp.vec3)
                self._made_rgba = wp.array(np.ascontiguousarray(renderer.rgba_made, np.float32), dtype=wp.vec4)
                self.vrgb = wp.zeros((n, len(made.vertex_geom)), dtype=wp.vec3)
            # the mesh layer each view's splats are composited onto: one ray-tracing context per set of hidden geoms
            self._layers: dict[str, tuple[Any, int, int, wp.array, wp.array]] = {}
            by_hidden: dict[bytes, list[str]] = {}
            for v, cam in self.views.items():
                hidden = renderer.mesh_layer_hidden(cam)
                if hidden is not None:
                    by_hidden.setdefault(np.asarray(hidden, np.int32).tobytes(), []).append(v)
            for key, group in by_hidden.items():
                rc = render_context(m, n, {self.cameras[v]: self.sizes[v] for v in group}, depth=True,
                                    hidden=np.frombuffer(key, np.int32))
                rgb_adr, depth_adr = rc.rgb_adr.numpy(), rc.depth_adr.numpy()
                for i, v in enumerate(group):
                    s = self.sizes[v]
                    self._layers[v] = (rc, int(rgb_adr[i]), int(depth_adr[i]),
                                       wp.zeros((n, s.height, s.width), dtype=wp.vec3),
                                       wp.zeros((n, s.height, s.width), dtype=float))
        self._contexts = list({id(x[0]): x[0] for x in self._layers.values()}.values())

    def render(self, kinematics: bool = True, camlight: bool = True) -> dict[str, Any]:
        """Every world's views at the device's current state into :attr:`images` (view -> (nworld, H, W, 3) uint8
        warp arrays, overwritten by the next call). ``kinematics`` / ``camlight`` False: the device's kinematics /
        camera and light poses are current already. Launches, and one count copied back per view."""
        p, mjw = self.physics, self._mjw
        m, d, n = p.m, p.d, p.nworld
        raster = self.renderer.rasterizer
        # the worlds' lights and colours (a host render through the same renderer sets one set for all)
        raster.set_world_light_rows(self.lights, self.ambient)
        if self.vrgb is not None:
            raster.set_world_vertex_colors(self.vrgb)
        with wp.ScopedDevice(p.device):
            if kinematics:
                mjw.kinematics(m, d)
            if camlight:
                mjw.com_pos(m, d)  # lights and cameras that track a subtree's centre of mass read it
                mjw.camlight(m, d)
            wp.launch(body_poses, dim=(n, self.poses.shape[1]), inputs=[d.xpos, d.xquat], outputs=[self.poses])
            if self.renderer.model.nlight:
                wp.launch(world_lights, dim=(n, self.renderer.model.nlight), inputs=[
                    m.light_type, m.light_active, m.light_ambient, m.light_diffuse, m.light_specular,
                    m.light_attenuation, m.light_cutoff, m.light_exponent, d.light_xpos, d.light_xdir, self._head],
                    outputs=[self.lights])
            if self.vrgb is not None:
                wp.launch(vertex_colours, dim=self.vrgb.shape, inputs=[
                    m.geom_rgba, self._vgeom, self._vrgb0, self._made_rgba], outputs=[self.vrgb])
            for rc in self._contexts:
                mjw.refit_bvh(m, d, rc)
                mjw.render(m, d, rc)
            for v, cam in self.cameras.items():
                s = self.sizes[v]
                views = self.cams[v]
                wp.launch(camera_views, dim=n, inputs=[m.cam_fovy, m.cam_sensorsize, m.cam_intrinsic, d.cam_xpos,
                                                       d.cam_xmat, cam, s.width, s.height], outputs=[views])
                md = mc = None
                layer = self._layers.get(v)
                if layer is not None:
                    rc, rgb_adr, depth_adr, mc, md = layer
                    wp.launch(mesh_layer, dim=(n, s.height, s.width),
                              inputs=[rc.rgb_data, rc.depth_data, rgb_adr, depth_adr], outputs=[mc, md])
                f = raster.render_arrays(self.poses, views, s.width, s.height, mesh_depth=md, mesh_rgb=mc,
                                         to_host=False, depth=False)
                wp.launch(to_rgb8, dim=(n, s.height, s.width), inputs=[f.rgb], outputs=[self.images[v]])
        self.renderer.forget_shading()  # its next host render sets its own lights and colours again
        return self.images
