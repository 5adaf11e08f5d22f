"""MuJoCo Warp's batch ray tracer as the device cameras use it: a render context that draws what MuJoCo's OpenGL
renderer draws for the same cameras (the geom groups :class:`~dostwins.render.mesh.MeshRenderer` shows, the geoms a
render leaves out moved to its hidden group, each camera's pinhole kept at its image's size), and its packed pixels.

    rc = render_context(model, nworld, {camera_id: ImageSize(...)}, depth=True, hidden=geom_ids)
    mjw.refit_bvh(m, d, rc); mjw.render(m, d, rc)   # rc.rgb_data: one packed uint32 per pixel (packed_rgb)
"""

from __future__ import annotations

import copy
from typing import Any

import mujoco
import numpy as np
import warp as wp

from dexvla.data.imagesize import ImageSize

from ..render.mesh import GEOM_GROUPS, HIDDEN_GROUP


def ray_tracing_model(model: mujoco.MjModel, sizes: dict[int, ImageSize],
                      hidden: np.ndarray | None = None) -> mujoco.MjModel:
    """A copy of ``model`` for MJWarp's ``create_render_context`` (which reads which geoms it draws and each
    camera's rays from it): the geoms ``hidden`` in :data:`~dostwins.render.mesh.HIDDEN_GROUP`, and every camera of
    ``sizes`` (camera id -> rendered size) with intrinsics whose sensor has another aspect than its image given a
    sensor of the image's aspect and the focal length and principal point that keep its pinhole (MJWarp crops such a
    sensor to the image; MuJoCo's OpenGL renderer and :func:`dostwins.scene.cameras.intrinsics_matrix` scale each
    axis)."""
    out = copy.deepcopy(model)
    if hidden is not None and len(hidden):
        out.geom_group[np.asarray(hidden, np.int64)] = HIDDEN_GROUP
    for cam, size in sizes.items():
        sx, sy = (float(v) for v in out.cam_sensorsize[cam])
        if sx > 0 and sy > 0:
            k = sx * size.height / size.width / sy  # the new sensor height over the old
            out.cam_sensorsize[cam, 1] = sy * k
            out.cam_intrinsic[cam, 1] *= k
            out.cam_intrinsic[cam, 3] *= k
    return out


def render_context(model: mujoco.MjModel, nworld: int, sizes: dict[int, ImageSize], depth: bool = False,
                   hidden: np.ndarray | None = None) -> Any:  # noqa: ANN401 - a mujoco_warp RenderContext
    """MJWarp's render context of the cameras ``sizes`` (camera id -> image size, in that order: ``rgb_adr[i]`` is
    the i-th camera's) of ``nworld`` worlds of ``model``, drawing the geoms MuJoCo's renderer shows but ``hidden``
    (:func:`ray_tracing_model`); RGB, and z depth with ``depth``. On the current Warp device."""
    import mujoco_warp as mjw

    return mjw.create_render_context(
        ray_tracing_model(model, sizes, hidden), nworld=nworld,
        cam_res=[(s.width, s.height) for s in sizes.values()], render_rgb=True, render_depth=depth,
        cam_active=list(sizes), enabled_geom_groups=list(GEOM_GROUPS))


@wp.func
def packed_rgb(v: wp.uint32) -> wp.vec3:
    """The ray tracer's packed pixel (b in bits 0-7, g 8-15, r 16-23) as (r, g, b) in 0..255."""
    return wp.vec3(float((v >> wp.uint32(16)) & wp.uint32(0xFF)), float((v >> wp.uint32(8)) & wp.uint32(0xFF)),
                   float(v & wp.uint32(0xFF)))
