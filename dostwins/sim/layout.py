"""The model fields an episode's layout changes (:meth:`dostwins.scene.build.Scene.reset`, task resets): fixtures
moved, colours drawn, lights and cameras jittered. A batched backend holds them per world; a shared renderer
takes a world's before drawing it."""

from __future__ import annotations

import mujoco

LAYOUT_FIELDS = ("body_pos", "body_quat", "geom_rgba", "light_diffuse", "cam_pos", "cam_quat")


def copy_layout(src: mujoco.MjModel, dst: mujoco.MjModel) -> None:
    """Give ``dst`` the layout fields of ``src`` (two models of one scene)."""
    for f in LAYOUT_FIELDS:
        getattr(dst, f)[:] = getattr(src, f)
