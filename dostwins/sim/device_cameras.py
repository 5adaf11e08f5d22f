"""The policy cameras of every world of a ``mjwarp`` batch, rendered on its device: images that never leave it.

    cams = DeviceCameras(batch.physics)          # the worlds' views (TwinEnv.views), their sizes
    cams.render()                                # camera and light poses, BVH refit, ray tracing, the splats
    cams.images["wrist"]                         # warp array (nworld, H, W, 3) uint8 on the device
    cams.torch()                                 # the same as torch tensors (zero copy)

A ``mesh``-mode camera is drawn by MuJoCo Warp's batch ray tracer (``create_render_context`` / ``refit_bvh`` /
``render``) on the batch's model, whose layout fields (colours, lights, cameras, fixtures) are per world, so each
world's image shows its own episode. It draws what MuJoCo's OpenGL renderer draws (the geom groups it shows,
textures, lights; measured on pick_cube at 96x96: 43.7 dB PSNR for the front camera, 35.7 dB for the wrist's,
tests/dostwins/sim/test_device_cameras.py). A ``splat`` or ``hybrid`` camera is drawn by the splat rasterizer for
all worlds at once, composited onto a ray-traced mesh layer (:mod:`dostwins.sim.device_splats`). Cameras with an
appearance calibration's colour transform or a background photo are rendered on the host (refused here with one
line).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import warp as wp

from .device_splats import DeviceSplats
from .ray_tracing import packed_rgb, render_context

if TYPE_CHECKING:
    from .mjwarp import WarpPhysics

@wp.kernel
def unpack_rgb8(
    # Render:
    packed_in: wp.array2d[wp.uint32],
    adr: int,
    # Out:
    rgb_out: wp.array4d[wp.uint8],
) -> None:
    # the ray tracer's packed pixels of one camera as (world, row, column, channel) uint8
    w, y, x = wp.tid()
    c = packed_rgb(packed_in[w, adr + y * rgb_out.shape[2] + x])
    for j in range(3):
        rgb_out[w, y, x, j] = wp.uint8(int(c[j]))


class DeviceCameras:
    def __init__(self, physics: WarpPhysics, views: tuple[str, ...] | None = None, render_mode: str | None = None):
        """The cameras of ``views`` (default: every view of the worlds, ``TwinEnv.views``) for every world of
        ``physics``, at the views' sizes. ``render_mode``: the mode the worlds were built with for every camera
        (``TwinEnv(render_mode=)``; None: each camera's own). A ValueError names a camera the device does not
        render."""
        import mujoco_warp as mjw

        self._mjw = mjw
        self.physics = physics
        env = physics.worlds[0]
        scene = env.scene
        names = tuple(env.views) if views is None else tuple(views)
        unknown = [v for v in names if v not in env.views]
        if unknown:
            raise ValueError(f"DeviceCameras: no view {unknown[0]!r} in these worlds (views: {', '.join(env.views)})")
        declared = {c.name: c for c in scene.spec.cameras}
        calibrated = scene.appearance.cameras if scene.appearance is not None else {}
        modes = {}
        for v in names:
            cam = env.views[v][0]
            spec = declared.get(cam)
            modes[v] = render_mode or (spec.mode if spec is not None else "mesh")
            if spec is not None and spec.background is not None:
                raise ValueError(f"DeviceCameras: camera {cam!r} has a background photo (composited on the host)")
            if cam in calibrated:
                raise ValueError(f"DeviceCameras: camera {cam!r} has an appearance colour transform (applied on "
                                 "the host)")
        self.views = names
        m = env.model
        self.sizes = {v: env.views[v][1] for v in names}
        n, dev = physics.nworld, physics.device
        self.splats: DeviceSplats | None = None
        splatted = {v: env.views[v][0] for v in names if modes[v] != "mesh"}
        if splatted:  # the host's renderer of these cameras, its splats on the device (a hybrid one without scans
            from ..render.twin import TwinRenderer  # renders meshes)

            try:  # making the splats from the meshes reads MuJoCo's OpenGL render of each camera once
                renderer = TwinRenderer(scene, {cam: self.sizes[v] for v, cam in splatted.items()},
                                        {cam: modes[v] for v, cam in splatted.items()}, device=str(dev))
            except Exception as e:  # noqa: BLE001 - said in one line with what it needs
                raise RuntimeError(f"DeviceCameras: making the splats of {', '.join(splatted.values())} needs an "
                                   f"OpenGL context once (MUJOCO_GL=egl or osmesa): {type(e).__name__}: {e}") from e
            splatted = {v: cam for v, cam in splatted.items() if renderer.modes[cam] != "mesh"}
            if splatted:
                self.splats = DeviceSplats(physics, renderer, splatted)
        self.meshes = tuple(v for v in names if v not in splatted)
        self.cameras = [m.camera(env.views[v][0]).id for v in self.meshes]
        self.context = None
        self._adr: list[int] = []
        with wp.ScopedDevice(dev):
            if self.meshes:
                self.context = render_context(m, n, {c: self.sizes[v] for c, v in zip(self.cameras, self.meshes)})
                self._adr = [int(a) for a in self.context.rgb_adr.numpy()]
            self.images = {v: wp.zeros((n, self.sizes[v].height, self.sizes[v].width, 3), dtype=wp.uint8)
                           for v in self.meshes}
        if self.splats is not None:
            self.images.update(self.splats.images)
        self.images = {v: self.images[v] for v in names}  # the views' order

    def render(self, kinematics: bool = True) -> dict[str, Any]:
        """Every world's cameras at the device's current state into :attr:`images` (view -> (nworld, H, W, 3)
        uint8 warp arrays, overwritten by the next call). ``kinematics`` False: the device's kinematics are current
        already (``DeviceJudge.launch`` ran them), not run again. Launches only, but for splat and hybrid cameras: one
        count copied back per camera (the size of its sort)."""
        p, mjw, rc = self.physics, self._mjw, self.context  # (the launches below run on the physics' device)
        with wp.ScopedDevice(p.device):
            if kinematics:
                mjw.kinematics(p.m, p.d)
            mjw.com_pos(p.m, p.d)  # lights and cameras that track a subtree's centre of mass read it
            mjw.camlight(p.m, p.d)
            if rc is not None:
                mjw.refit_bvh(p.m, p.d, rc)
                mjw.render(p.m, p.d, rc)
                for i, v in enumerate(self.meshes):
                    out = self.images[v]
                    wp.launch(unpack_rgb8, dim=out.shape[:3], inputs=[rc.rgb_data, self._adr[i]], outputs=[out])
        if self.splats is not None:
            self.splats.render(kinematics=False, camlight=False)
        return self.images

    def numpy(self) -> dict[str, np.ndarray]:
        """:attr:`images` copied to the host (arrays of their own: on Warp's CPU device ``.numpy()`` is a view the
        next render would overwrite)."""
        return {v: np.array(a.numpy()) for v, a in self.images.items()}

    def torch(self) -> dict[str, Any]:
        """:attr:`images` as torch uint8 tensors on the device, sharing the memory (no copy)."""
        return {v: wp.to_torch(a) for v, a in self.images.items()}
