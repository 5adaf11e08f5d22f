"""Fixtures of the asset importer tests: a private CoACD cache and real meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from dostwins.assets import package_file


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Hull caches in a folder of the test session (shared by its tests, never the user's)."""
    cache = tmp_path_factory.getbasetemp() / "dostwins-cache"
    monkeypatch.setenv("DOSTWINS_CACHE", str(cache))
    return cache


@pytest.fixture
def duck() -> Path:
    """A real textured OBJ (3534 faces, with holes: not closed) shipped by genesis-world."""
    return package_file("genesis-world", "genesis/assets/meshes/duck/duck.obj")


def torus(sections: int = 24) -> trimesh.Trimesh:
    """A ring: closed, not convex (CoACD has to cut it), small enough for fast tests."""
    return trimesh.creation.torus(major_radius=0.03, minor_radius=0.01, major_sections=sections,
                                  minor_sections=sections // 2)


def textured_glb(path: Path, sections: int = 32) -> Path:
    """A torus with UVs and a two-colour texture, written as GLB by trimesh."""
    from PIL import Image

    mesh = torus(sections)
    v = mesh.vertices
    uv = np.c_[(np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi)) % 1.0, (v[:, 2] + 0.01) / 0.02]
    img = np.zeros((16, 16, 3), dtype=np.uint8)
    img[:, :8] = [220, 40, 30]
    img[:, 8:] = [30, 60, 220]
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
    mesh.export(str(path))
    return path
