"""Decimated visual meshes of the built-in robots: their render cost cut, their collision meshes untouched.

The robots' source models carry dense visual meshes (the Panda: 134k visual faces, 397k rendered vertices) that
cap CPU rendering. ``write_visual_meshes`` takes every mesh a robot draws with a visual-only geom (no contacts),
as the compiled model holds it, back into the file's frame, decimates it with the importer's
:func:`~dostwins.assets.mesh_import.decimate_visual` to a share of a per-robot face budget (meshes of at most
``KEEP_FACES`` faces are kept whole) and writes it as
``assets/robot_meshes/<robot>/<mesh>.obj``. ``use_visual_meshes`` points a robot's visual geoms at those files
when it is built (a mesh that collision geoms also use is duplicated, so the collision geoms keep the
original); ``DOSTWINS_ROBOT_MESHES=full`` keeps the source meshes (the before of ``bench/robot_meshes.py``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from . import REPO_ASSETS

ROOT = REPO_ASSETS / "robot_meshes"
ENV = "DOSTWINS_ROBOT_MESHES"  # "full": the source models' visual meshes
FACE_BUDGETS = {"panda": 24000, "ur5e": 24000, "widowx": 12000, "aloha": 4000}  # visual faces per robot
KEEP_FACES = 1000  # meshes this small are not decimated
# mesh name prefixes decimated to a share of their own faces, outside the robot's budget: the 2F-85 fills the wrist
# camera's view, so it keeps more of its detail than the arm's links
SHARES = {"ur5e": {"2f85/": 0.35}}


def _safe(name: str) -> str:
    return name.replace("/", "__")


def _is_visual(g: Any) -> bool:
    import mujoco

    return g.type == mujoco.mjtGeom.mjGEOM_MESH and g.contype == 0 and g.conaffinity == 0


def use_visual_meshes(spec: Any, robot: str, root: Path | None = None) -> Any:
    """``spec`` (a robot's MjSpec) with its visual geoms on the decimated meshes under ``root/robot`` where they
    exist; unchanged when ``DOSTWINS_ROBOT_MESHES=full`` or the robot has none."""
    import mujoco

    folder = (ROOT if root is None else root) / robot
    if os.environ.get(ENV) == "full" or not folder.is_dir():
        return spec
    collide = {g.meshname for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH and not _is_visual(g)}
    made: dict[str, str] = {}
    for g in spec.geoms:
        if not _is_visual(g) or not g.meshname:
            continue
        path = folder / f"{_safe(g.meshname)}.obj"
        if not path.is_file():
            continue
        if g.meshname in collide:  # keep the original for the collision geoms
            if g.meshname not in made:
                made[g.meshname] = f"{g.meshname}__visual"
                spec.add_mesh(name=made[g.meshname], file=str(path))
            g.meshname = made[g.meshname]
        else:
            m = spec.mesh(g.meshname)
            m.file = str(path)
            m.scale = [1.0, 1.0, 1.0]
            m.refpos = [0.0, 0.0, 0.0]
            m.refquat = [1.0, 0.0, 0.0, 0.0]
    return spec


def write_visual_meshes(robot: str, faces: int | None = None, root: Path | None = None) -> dict[str, Any]:
    """Decimate ``robot``'s visual meshes into ``root/robot`` (default ``assets/robot_meshes``); returns the face
    counts before and after and the files."""
    import mujoco
    import trimesh

    from ..robots.registry import get_robot
    from .mesh_import import decimate_visual

    faces = FACE_BUDGETS.get(robot, 20000) if faces is None else faces
    saved = os.environ.get(ENV)
    os.environ[ENV] = "full"
    try:
        spec = get_robot(robot).build()
    finally:
        if saved is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = saved
    model = spec.compile()
    visual_names = sorted({g.meshname for g in spec.geoms if _is_visual(g) and g.meshname})
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, name) for name in visual_names}
    shares = SHARES.get(robot, {})

    def share(name: str) -> float | None:
        return next((s for prefix, s in shares.items() if name.startswith(prefix)), None)

    counts = {name: int(model.mesh_facenum[i]) for name, i in ids.items()}
    total = sum(counts.values())
    # small meshes (fingers, pads: thin parts close to the wrist camera) are kept whole; the large ones share the
    # rest of the budget in proportion to their size (meshes with a share of their own aside)
    budgeted = {name: n for name, n in counts.items() if share(name) is None}
    small_total = sum(n for n in budgeted.values() if n <= KEEP_FACES)
    large_total = sum(budgeted.values()) - small_total
    ratio = min(1.0, max(0.0, faces - small_total) / max(large_total, 1))
    folder = (ROOT if root is None else root) / robot
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.obj"):
        old.unlink()
    after = 0
    for name, i in ids.items():
        v0, nv = model.mesh_vertadr[i], model.mesh_vertnum[i]
        f0, nf = model.mesh_faceadr[i], model.mesh_facenum[i]
        v = model.mesh_vert[v0:v0 + nv].astype(np.float64)
        f = model.mesh_face[f0:f0 + nf].astype(np.int64)
        # back to the file's frame (MuJoCo moved the mesh to its centre of mass and principal axes, scaled)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.mesh_quat[i])
        v = v @ rot.reshape(3, 3).T + model.mesh_pos[i]
        mesh = trimesh.Trimesh(v, f, process=False)
        own = share(name)
        budget = nf if nf <= KEEP_FACES else max(KEEP_FACES, int(round(nf * (ratio if own is None else own))))
        small = decimate_visual(mesh, budget) if nf > budget else mesh
        lines = [f"# {robot} visual mesh {name}: {nf} -> {len(small.faces)} faces (dostwins.assets.robot_meshes)"]
        lines += [f"v {a:.6g} {b:.6g} {c:.6g}" for a, b, c in np.asarray(small.vertices)]
        lines += [f"f {a} {b} {c}" for a, b, c in np.asarray(small.faces) + 1]
        (folder / f"{_safe(name)}.obj").write_text("\n".join(lines) + "\n")
        after += len(small.faces)
    return {"robot": robot, "meshes": len(ids), "faces_before": total, "faces_after": after, "folder": str(folder)}
