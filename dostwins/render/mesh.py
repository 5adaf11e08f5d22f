"""Mesh rendering of scene cameras with MuJoCo's OpenGL renderer (EGL or OSMesa off screen).

Policy cameras render without shadows, reflections or multisampling (about 10x cheaper on CPU
renderers). One ``mujoco.Renderer`` is kept per image size (``sizes``: model camera name ->
:class:`~dexvla.data.imagesize.ImageSize`); RGB, depth (metres) and segmentation (geom ids, -1 for
background) come from the same scene update.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize, image_size

GEOM_GROUPS = (0, 1, 2)  # the geom groups policy cameras show (the scenes' visual geoms)
HIDDEN_GROUP = 5  # geom group no camera draws


class MeshRenderer:
    def __init__(self, model: mujoco.MjModel, sizes: dict[str, ImageSize],
                 geom_groups: tuple[int, ...] = GEOM_GROUPS):
        self.model = model
        self.sizes = {cam: image_size(size, f"camera {cam!r} size") for cam, size in sizes.items()}
        self._renderers: dict[ImageSize, mujoco.Renderer] = {}
        self.option = mujoco.MjvOption()
        for g in range(6):
            self.option.geomgroup[g] = 1 if g in geom_groups else 0
        for name in self.sizes:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
                raise KeyError(f"no camera {name!r}; cameras are "
                               f"{[model.camera(i).name for i in range(model.ncam)]}")

    def _renderer(self, size: ImageSize) -> mujoco.Renderer:
        r = self._renderers.get(size)
        if r is None:
            w, h = size.width, size.height
            if w > self.model.vis.global_.offwidth or h > self.model.vis.global_.offheight:
                self.model.vis.global_.offwidth = max(w, self.model.vis.global_.offwidth)
                self.model.vis.global_.offheight = max(h, self.model.vis.global_.offheight)
            try:
                r = self._renderers[size] = mujoco.Renderer(self.model, height=h, width=w)
            except mujoco.FatalError as e:
                raise RuntimeError(f"cannot render off screen ({e}); import dostwins before mujoco, or set "
                                   f"MUJOCO_GL=egl (or osmesa) before Python starts") from None
        return r

    def _update(self, r: mujoco.Renderer, data: mujoco.MjData, camera: str, hide: np.ndarray | None = None) -> None:
        if hide is not None and len(hide):
            # leave these geoms out of this frame: move them to a group the option does not draw
            groups = self.model.geom_group[hide].copy()
            self.model.geom_group[hide] = HIDDEN_GROUP
            try:
                r.update_scene(data, camera=camera, scene_option=self.option)
            finally:
                self.model.geom_group[hide] = groups
        else:
            r.update_scene(data, camera=camera, scene_option=self.option)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.scene.flags[flag] = 0

    def rgb(self, data: mujoco.MjData, camera: str, hide: np.ndarray | None = None) -> np.ndarray:
        """uint8 (H, W, 3); ``hide``: geom ids left out of the frame."""
        r = self._renderer(self.sizes[camera])
        self._update(r, data, camera, hide)
        return r.render()

    def depth(self, data: mujoco.MjData, camera: str, hide: np.ndarray | None = None,
              empty: float | None = None) -> np.ndarray:
        """float32 (H, W) z depth in metres; where no geom is seen, the far plane, or ``empty`` if given."""
        r = self._renderer(self.sizes[camera])
        r.enable_depth_rendering()
        try:
            self._update(r, data, camera, hide)
            d = r.render().astype(np.float32)
        finally:
            r.disable_depth_rendering()
        if empty is not None:
            far = self.model.vis.map.zfar * self.model.stat.extent
            d[d >= far * 0.999] = empty
        return d

    def segmentation(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """Geom id per pixel (-1 where no geom is seen)."""
        r = self._renderer(self.sizes[camera])
        r.enable_segmentation_rendering()
        try:
            self._update(r, data, camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int32)
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids, -1)

    def render_all(self, data: mujoco.MjData, cameras: list[str] | None = None) -> dict[str, np.ndarray]:
        return {c: self.rgb(data, c) for c in (cameras or list(self.sizes))}

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
