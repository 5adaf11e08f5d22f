"""Imported objects in scenes: ``asset = "<name>"``, resting stably on the table, grasped by the expert."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dostwins.assets import REPO_ASSETS
from dostwins.env import TwinEnv
from dostwins.scene.build import Scene
from dostwins.scene.spec import SceneError, load_scene, scene_from_dict

SCENE = REPO_ASSETS / "scenes" / "pick_bunny.toml"


def test_shipped_object_rests_on_the_table() -> None:
    scene = Scene(load_scene(SCENE))
    m, d = scene.model, mujoco.MjData(scene.model)
    ob = scene.objects["cube"]
    names = [m.geom(i).name for i in ob.geoms]
    assert names[0] == "cube/visual" and all(n.startswith("cube/hull") for n in names[1:])
    assert m.geom_contype[ob.geoms[0]] == 0 and (m.geom_contype[ob.geoms[1:]] == 1).all()
    assert m.body_mass[ob.body] == pytest.approx(0.03)
    for seed in range(2):
        scene.reset(d, np.random.default_rng(seed))
        p0, q0 = scene.object_pose(d, "cube")
        for _ in range(int(5.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        p1, q1 = scene.object_pose(d, "cube")
        assert np.linalg.norm(p1 - p0) < 1e-3  # placed resting: < 1 mm drift over 5 s, from the first step
        assert abs(abs(float(np.dot(q0, q1))) - 1) < 1e-4
        assert scene.touching(d, "cube") == {"world"}


def test_the_expert_grasps_an_imported_object() -> None:
    env = TwinEnv("pick_cube", scene="pick_bunny.toml", render=False)
    env.reset(3)
    expert = env.expert()
    info: dict = {}
    for _ in range(env.task.horizon):
        _o, _r, terminated, truncated, info = env.step(expert.act(env))
        if terminated or truncated:
            break
    assert info["success"] and env.scene.held(env.data, "cube"), info


def test_asset_field_errors(tmp_path: Path) -> None:
    base = {"name": "s", "objects": [{"name": "o", "asset": "no_such_object"}]}
    with pytest.raises(SceneError, match=r"objects\[0\]\.asset: .*no imported object 'no_such_object'.*bunny"):
        scene_from_dict(base)
    with pytest.raises(SceneError, match="takes its shape from the asset"):
        scene_from_dict({"name": "s", "objects": [{"name": "o", "asset": "bunny", "shape": "box", "size": [1, 1, 1]}]})
    spec = scene_from_dict({"name": "s", "objects": [{"name": "a", "asset": "bunny", "pos": [0.1, 0]},
                                                     {"name": "b", "asset": "bunny", "mass": 0.06, "pos": [-0.1, 0]}]})
    scene = Scene(spec)  # the same asset twice: names kept apart, mass rescaled with its inertia
    m = scene.model
    a, b = scene.objects["a"].body, scene.objects["b"].body
    assert m.body_mass[b] == pytest.approx(2 * m.body_mass[a])
    assert np.allclose(m.body_inertia[b], 2 * m.body_inertia[a])
