"""dostwins asset import: real and generated meshes, textures, the hull cache, the MJCF fragment, bad input."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
from PIL import Image

from dostwins.assets.mesh_import import MeshError, decimate_visual, load_mesh, repair, up_rotation
from dostwins.assets.object_import import ImportOptions, import_mesh
from dostwins.assets.objects import load_object
from dostwins.cli import main

from .conftest import textured_glb, torus


def test_real_textured_obj_with_holes(duck: Path, tmp_path: Path) -> None:
    with pytest.raises(MeshError, match="not closed .*open edges.*--allow-open"):
        import_mesh(duck, ImportOptions(name="duck", scale=0.0002, up="y", out=tmp_path))
    assert not (tmp_path / "duck").exists()  # a refused import leaves nothing
    r = import_mesh(duck, ImportOptions(name="duck", scale=0.0002, up="y", faces=1500, hulls="3", out=tmp_path,
                                        allow_open=True, threshold=0.2))
    assert r.repair.open_edges > 0 and not r.repair.watertight and r.mass_from == "hulls"
    assert r.visual_faces <= 1500 and 1 <= r.hull_count <= 3
    folder = tmp_path / "duck"
    meta = tomllib.loads((folder / "meta.toml").read_text())
    assert meta["hull_count"] == r.hull_count and meta["files"]["texture"] == "texture.png"
    assert 0.04 < max(meta["extent"]) < 0.09  # ~7 cm, z up
    assert meta["extent"][2] == pytest.approx(r.extent[2])
    # the fragment compiles alone, with the mass and a positive definite inertia at the centre of mass
    model = mujoco.MjModel.from_xml_path(str(folder / "object.xml"))
    b = model.body("duck").id
    assert model.body_mass[b] == pytest.approx(meta["mass"])
    assert np.all(model.body_inertia[b] > 0) and np.allclose(model.body_ipos[b], 0)
    assert model.ntex == 1 and model.nmesh == 1 + r.hull_count
    # the texture survived decimation: the preview shows the duck's yellow
    px = np.asarray(Image.open(folder / "preview.png").convert("RGB")).reshape(-1, 3).astype(int)
    yellow = (px[:, 0] > 150) & (px[:, 1] > 150) & (px[:, 2] < 80)
    assert yellow.mean() > 0.05
    assert load_object("duck", tmp_path).rest_height(np.eye(3)) > 0.01


def test_closed_mesh_mass_inertia_and_hull_cache(tmp_path: Path) -> None:
    src = torus().export(str(tmp_path / "ring.stl")) and tmp_path / "ring.stl"
    opts = ImportOptions(name="ring", density=800.0, out=tmp_path / "objs", preview=False)
    r1 = import_mesh(src, opts)
    assert r1.repair.watertight and r1.mass_from == "mesh" and not r1.cached_hulls
    exact = torus()
    exact.density = 800.0
    assert r1.mass == pytest.approx(exact.mass, rel=1e-6)
    assert np.allclose(sorted(r1.inertia[:3]), sorted(np.diag(exact.moment_inertia)), rtol=1e-5)
    assert r1.hull_count >= 4  # a ring is not convex: CoACD cuts it
    assert r1.hull_error.mesh_to_hulls_max < 0.003 and 0.9 < r1.hull_error.volume_ratio < 1.6
    t = time.monotonic()
    r2 = import_mesh(src, ImportOptions(name="ring", density=800.0, out=tmp_path / "objs", preview=False, force=True))
    assert r2.cached_hulls and r2.hull_count == r1.hull_count and time.monotonic() - t < 3
    r3 = import_mesh(src, ImportOptions(name="ring2", density=800.0, threshold=0.2, out=tmp_path / "objs",
                                        preview=False))
    assert not r3.cached_hulls  # other settings, another cache entry
    with pytest.raises(MeshError, match="exists already"):
        import_mesh(src, opts)


def test_textured_glb_keeps_uvs_through_decimation(tmp_path: Path) -> None:
    glb = textured_glb(tmp_path / "ring.glb", sections=48)
    mesh, warnings = load_mesh(glb)
    assert not warnings and mesh.visual.kind == "texture"
    small = decimate_visual(mesh, 600)
    assert len(small.faces) <= 600 and small.visual.uv.shape == (len(small.vertices), 2)
    # carried UVs: each new vertex's u still tells its angle around the ring
    v = small.vertices
    u = (np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi)) % 1.0
    d = np.abs(small.visual.uv[:, 0] - u)
    assert np.median(np.minimum(d, 1 - d)) < 0.01
    r = import_mesh(glb, ImportOptions(name="ring", faces=600, hulls="4", out=tmp_path, up="z"))
    assert r.visual_faces <= 600
    assert (tmp_path / "ring" / "texture.png").is_file()
    px = np.asarray(Image.open(tmp_path / "ring" / "preview.png").convert("RGB")).reshape(-1, 3).astype(int)
    assert ((px[:, 0] > 120) & (px[:, 2] < 90)).mean() > 0.01 and ((px[:, 2] > 120) & (px[:, 0] < 90)).mean() > 0.01


def test_repair_reports_what_it_fixed() -> None:
    m = torus(16)
    faces = np.r_[m.faces, m.faces[:5], [[0, 0, 1]]]  # duplicates and a degenerate face
    split = trimesh.Trimesh(np.r_[m.vertices, m.vertices[:3]], faces, process=False)
    solid, rep = repair(split)
    assert rep.duplicate_faces == 5 and rep.degenerate_faces == 1 and rep.watertight
    hole = trimesh.Trimesh(m.vertices, m.faces[1:], process=False)  # one face missing: filled
    solid, rep = repair(hole)
    assert rep.holes_filled and rep.watertight
    assert np.allclose(up_rotation("y") @ [0, 1, 0], [0, 0, 1]) and np.allclose(up_rotation("-z") @ [0, 0, -1],
                                                                                 [0, 0, 1])


def test_bad_meshes_get_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    cube = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    nonmanifold = trimesh.Trimesh(np.r_[cube.vertices, [[0.0, 0.0, 0.1]]], np.r_[cube.faces, [[0, 1, 8]]],
                                  process=False)
    nm = tmp_path / "fin.ply"
    nonmanifold.export(str(nm))
    fine = cube.subdivide().subdivide()
    open_box = trimesh.Trimesh(fine.vertices, fine.faces[fine.face_normals[:, 2] < 0.9], process=False)  # no top
    ob = tmp_path / "open.stl"
    open_box.export(str(ob))
    huge = tmp_path / "huge.stl"
    with open(huge, "wb") as f:
        f.truncate(600 * 2 ** 20)  # sparse: costs no disk
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    nomat = tmp_path / "nomat.obj"
    nomat.write_text("mtllib gone.mtl\n" + "\n".join(f"v {a} {b} {c}" for a, b, c in cube.vertices) + "\n"
                     + "\n".join(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in cube.faces) + "\n")
    cases = [(empty, "empty"), (nm, "not a manifold surface"), (ob, "not closed"), (huge, "too large"),
             (tmp_path / "missing.obj", "no such mesh file"), (tmp_path / "x.fbx", "no such mesh file")]
    for path, msg in cases:
        assert main(["asset", "import", str(path), "--name", "x", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and msg in err, (path, err)
    (tmp_path / "x.fbx").write_text("")
    assert main(["asset", "import", str(tmp_path / "x.fbx"), "--name", "x", "--out", str(tmp_path / "o")]) == 2
    assert "unsupported mesh format" in capsys.readouterr().err
    assert main(["asset", "import", str(flat), "--name", "x", "--out", str(tmp_path / "o"), "--allow-open"]) == 2
    assert "flat" in capsys.readouterr().err
    assert main(["asset", "import", str(ob), "--name", "x", "--out", str(tmp_path / "o"), "--scale", "100",
                 "--allow-open"]) == 2
    assert "is the file in mm or cm" in capsys.readouterr().err
    for bad, msg in ((["--hulls", "0"], "--hulls"), (["--up", "w"], "--up"), (["--scale", "-1"], "--scale")):
        assert main(["asset", "import", str(nomat), "--name", "x", "--out", str(tmp_path / "o"), *bad]) == 2
        assert msg in capsys.readouterr().err
    # a missing material library is a warning, and the mesh is still imported
    assert main(["asset", "import", str(nomat), "--name", "box", "--out", str(tmp_path / "o"), "--hulls", "1",
                 "--mass", "0.1", "--no-preview"]) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "gone.mtl is missing" in out and "mass 100.0 g" in out
    assert not list((tmp_path / "o").glob(".*tmp*"))  # no temp folders left behind
