"""A preview picture of an imported object: its MJCF fragment compiled alone and rendered by MuJoCo off screen
from a three-quarter view that frames the whole object."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import look_at_quat

PREVIEW_SIZE = 256


def render_fragment(fragment: Path, size: int = PREVIEW_SIZE) -> np.ndarray:
    """An RGB image (size x size) of the body in ``fragment`` on a light background."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(fragment))
    model0 = spec.compile()
    lo, hi = model0.geom_aabb[:, :3] - model0.geom_aabb[:, 3:], model0.geom_aabb[:, :3] + model0.geom_aabb[:, 3:]
    radius = float(np.linalg.norm(np.max(np.abs(np.r_[lo, hi]), axis=0))) or 0.05
    eye = np.array([1.0, -1.2, 0.9]) / np.linalg.norm([1.0, -1.2, 0.9]) * radius * 3.2
    spec.worldbody.add_camera(name="preview", pos=eye, quat=look_at_quat(eye, (0, 0, 0), (0, 0, 1)), fovy=40)
    spec.worldbody.add_light(pos=eye * 2, dir=-eye, diffuse=[0.7, 0.7, 0.7], castshadow=False)
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.map.znear = 0.001
    spec.visual.global_.offwidth = spec.visual.global_.offheight = size
    model = spec.compile()
    model.vis.quality.offsamples = 0
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height=size, width=size) as r:
        r.update_scene(data, camera="preview")
        for flag in (mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_SHADOW):
            r.scene.flags[flag] = 0
        return r.render().copy()


def write_preview(fragment: Path, out: Path, size: int = PREVIEW_SIZE) -> Path:
    from PIL import Image

    Image.fromarray(render_fragment(fragment, size)).save(out)
    return out
