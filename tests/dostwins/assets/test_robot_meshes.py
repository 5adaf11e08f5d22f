"""The built-in robots' decimated visual meshes: fewer faces drawn, collision and physics unchanged."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dostwins.assets.robot_meshes import ENV, use_visual_meshes, write_visual_meshes
from dostwins.robots import get_robot


def _models(robot: str, monkeypatch: pytest.MonkeyPatch) -> tuple[mujoco.MjModel, mujoco.MjModel]:
    monkeypatch.setenv(ENV, "full")
    full = get_robot(robot).build().compile()
    monkeypatch.delenv(ENV)
    return full, get_robot(robot).build().compile()


def _mesh_faces(m: mujoco.MjModel, visual: bool) -> int:
    is_vis = (m.geom_contype == 0) & (m.geom_conaffinity == 0)
    ids = {int(i) for i in m.geom_dataid[(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (is_vis == visual)]}
    return sum(int(m.mesh_facenum[i]) for i in ids)


@pytest.mark.parametrize(("robot", "fewer"), [("panda", 3.0), ("ur5e", 1.5)])  # ur5e: its gripper is kept whole
def test_visual_meshes_decimated_collision_unchanged(robot: str, fewer: float, monkeypatch: pytest.MonkeyPatch) -> None:
    full, dec = _models(robot, monkeypatch)
    assert full.ngeom == dec.ngeom and full.nbody == dec.nbody
    assert _mesh_faces(dec, visual=True) * fewer < _mesh_faces(full, visual=True)
    collide = np.flatnonzero(full.geom_contype != 0)
    for g in collide:  # the same geoms collide, with the same shapes
        assert dec.geom_type[g] == full.geom_type[g] and np.allclose(dec.geom_size[g], full.geom_size[g])
        if full.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            a, b = full.geom_dataid[g], dec.geom_dataid[g]
            va = full.mesh_vert[full.mesh_vertadr[a]: full.mesh_vertadr[a] + full.mesh_vertnum[a]]
            vb = dec.mesh_vert[dec.mesh_vertadr[b]: dec.mesh_vertadr[b] + dec.mesh_vertnum[b]]
            assert np.array_equal(va, vb)
    np.testing.assert_array_equal(full.body_mass, dec.body_mass)
    states = []
    for m in (full, dec):
        d = mujoco.MjData(m)
        d.ctrl[:] = 0.3 * m.actuator_ctrlrange[:, 1]
        mujoco.mj_step(m, d, nstep=200)
        states.append(d.qpos.copy())
    np.testing.assert_array_equal(*states)  # visual meshes do not touch the physics


def test_write_and_use_visual_meshes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    info = write_visual_meshes("widowx", faces=4000, root=tmp_path)
    assert info["faces_before"] > info["faces_after"] and len(list((tmp_path / "widowx").glob("*.obj"))) == 12
    monkeypatch.setenv(ENV, "full")
    spec = get_robot("widowx").build()
    monkeypatch.delenv(ENV)
    model = use_visual_meshes(spec, "widowx", root=tmp_path).compile()
    assert _mesh_faces(model, visual=True) == info["faces_after"]
    monkeypatch.setenv(ENV, "full")  # the switch keeps the source meshes
    spec = use_visual_meshes(get_robot("widowx").build(), "widowx", root=tmp_path)
    assert _mesh_faces(spec.compile(), visual=True) == info["faces_before"]
