"""dostwins asset import --points: a point cloud sampled from a real scan, meshed and imported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from dostwins.assets import package_file
from dostwins.cli import main


def _cloud(path: Path, n: int = 6000, colour: bool = True) -> trimesh.Trimesh:
    bunny = trimesh.load(str(package_file("genesis-world", "genesis/assets/meshes/bunny.obj")), force="mesh")
    bunny.apply_scale(0.05)
    pts, _ = trimesh.sample.sample_surface_even(bunny, n, seed=0)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colour:
        pc.colors = o3d.utility.Vector3dVector(np.tile([[0.8, 0.5, 0.2]], (len(pts), 1)))
    o3d.io.write_point_cloud(str(path), pc)
    return bunny


def test_point_cloud_to_object(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bunny = _cloud(tmp_path / "scan.ply")
    assert main(["asset", "import", "--points", str(tmp_path / "scan.ply"), "--name", "scan", "--out",
                 str(tmp_path / "o"), "--faces", "3000", "--hulls", "6", "--up", "y", "--no-preview"]) == 0
    out = capsys.readouterr().out
    assert "collision:" in out
    import tomllib

    meta = tomllib.loads((tmp_path / "o" / "scan" / "meta.toml").read_text())
    assert meta["source"].endswith("(point cloud, Poisson depth 8)")
    assert meta["volume"] == pytest.approx(bunny.volume, rel=0.2)  # the surface closes around the scan
    # axis-aligned extents: the import tilts the object onto its stable rest, which changes them by a few mm
    assert sorted(meta["extent"]) == pytest.approx(sorted(bunny.extents), abs=0.008)
    assert meta["hull_error"]["mesh_to_hulls_max_mm"] < 5
    assert meta["rgba"][:3] == pytest.approx([0.8, 0.5, 0.2], abs=0.02)  # point colours kept as vertex colours


def test_bad_point_clouds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    few = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
    o3d.io.write_point_cloud(str(tmp_path / "few.ply"), few)
    for args, msg in (([str(tmp_path / "few.ply")], "needs at least 200"),
                      ([str(tmp_path / "none.ply")], "no such point cloud"),
                      ([str(tmp_path / "few.xyz")], "takes a .ply")):
        assert main(["asset", "import", "--points", *args, "--name", "x", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and msg in err and err.count("\n") == 1, err
    assert main(["asset", "import", "--name", "x"]) == 2
    assert "give a mesh file or --points" in capsys.readouterr().err
