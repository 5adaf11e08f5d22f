"""The collision shape of an imported object: convex pieces from CoACD (approximate convex decomposition),
cached by the content of the mesh and the settings, and how far the pieces are from the mesh.

CoACD's settings trade quality for time: ``threshold`` is the concavity each piece may keep (fraction of the
mesh's size; smaller = more, tighter pieces), ``max_hulls`` caps the count (-1: as many as the threshold
needs), the MCTS search sizes and ``resolution`` (voxel samples of the concavity measure) bound the time.
Closed 2-manifold input skips CoACD's remeshing preprocess, which inflates pieces by about a millimetre.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from .mesh_import import MeshError
from .options import HullSettings

CACHE_ENV = "DOSTWINS_CACHE"  # where caches live (default ~/.cache/dostwins)


def cache_root() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "dostwins")


def content_key(solid: trimesh.Trimesh, settings: HullSettings) -> str:
    """A hash of the mesh's vertices and faces and of every setting: the cache key."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(solid.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(solid.faces, dtype=np.int64).tobytes())
    h.update(repr(sorted(asdict(settings).items())).encode())
    return h.hexdigest()[:32]


def convex_pieces(solid: trimesh.Trimesh, settings: HullSettings, cache: Path | None = None
                  ) -> tuple[list[trimesh.Trimesh], bool]:
    """Convex pieces covering ``solid`` and whether they came from the cache (``cache`` folder, default
    ``cache_root()/coacd``; files are plain ``.npz`` arrays)."""
    cache = cache_root() / "coacd" if cache is None else cache
    path = cache / f"{content_key(solid, settings)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            n = int(z["count"])
            return [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"], process=False) for i in range(n)], True
    if settings.max_hulls == 1:
        pieces = [solid.convex_hull]
    else:
        coarse = solid
        if len(solid.faces) > settings.solid_faces:
            small = solid.simplify_quadric_decimation(face_count=settings.solid_faces)
            coarse = trimesh.Trimesh(small.vertices, small.faces)
        pieces = _coacd(coarse, settings)
    pieces = [_small_hull(p, settings.max_hull_vertices) for p in pieces]
    pieces = [p for p in pieces if len(p.faces) >= 4 and p.volume > 0]
    if not pieces:
        raise MeshError("convex decomposition gave no pieces with volume (is the mesh flat?)")
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    arrays = {"count": np.array(len(pieces))}
    for i, p in enumerate(pieces):
        arrays[f"v{i}"] = np.asarray(p.vertices, dtype=np.float64)
        arrays[f"f{i}"] = np.asarray(p.faces, dtype=np.int64)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return pieces, False


def _coacd(solid: trimesh.Trimesh, s: HullSettings) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    mode = "off" if solid.is_watertight and solid.is_winding_consistent else "auto"
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(solid.vertices), np.asarray(solid.faces)),
                            threshold=s.threshold, max_convex_hull=s.max_hulls, preprocess_mode=mode,
                            resolution=s.resolution, mcts_nodes=s.mcts_nodes, mcts_iterations=s.mcts_iterations,
                            mcts_max_depth=s.mcts_max_depth, max_ch_vertex=s.max_hull_vertices, seed=s.seed)
    return [trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False) for v, f in parts]


def _small_hull(piece: trimesh.Trimesh, max_vertices: int) -> trimesh.Trimesh:
    """The convex hull of a piece, its vertex count cut to ``max_vertices`` by decimation if needed."""
    hull = piece.convex_hull
    if len(hull.vertices) > max_vertices:
        small = hull.simplify_quadric_decimation(face_count=max(4, 2 * max_vertices - 4))
        hull = trimesh.Trimesh(small.vertices, small.faces).convex_hull
    return hull


@dataclass
class HullError:
    """Distances (metres) between the mesh surface and the pieces' outer surface, from samples of both."""

    mesh_to_hulls_mean: float  # how far the mesh's surface is from the nearest piece (uncovered or hollow parts)
    mesh_to_hulls_max: float
    hulls_to_mesh_mean: float  # how far the pieces' surface stands off the mesh (bulges that touch too early)
    hulls_to_mesh_max: float
    volume_ratio: float  # sum of piece volumes / mesh volume (overlaps count twice)


def hull_error(solid: trimesh.Trimesh, pieces: list[trimesh.Trimesh], samples: int = 4000, seed: int = 0) -> HullError:
    """Both one-sided distances between the solid's surface and the union of the pieces' surfaces (points of
    one piece inside another are not on the union's surface and are left out), and the volume ratio."""
    rng = np.random.default_rng(seed)
    on_mesh = _sample(solid, samples, rng)
    hull_pts = []
    total_area = sum(p.area for p in pieces) or 1.0
    for i, p in enumerate(pieces):
        pts = _sample(p, max(64, int(samples * p.area / total_area)), rng)
        inside_other = np.zeros(len(pts), dtype=bool)
        for j, q in enumerate(pieces):
            if j != i:
                inside_other |= _inside_convex(q, pts, margin=1e-6)
        hull_pts.append(pts[~inside_other])
    on_hulls = np.concatenate(hull_pts) if hull_pts else np.zeros((0, 3))
    d_mh = np.min([np.abs(_plane_distance(p, on_mesh)) for p in pieces], axis=0) if pieces else np.zeros(0)
    # a mesh point inside a piece is covered; its distance to the union's surface is not an error
    covered = np.zeros(len(on_mesh), dtype=bool)
    for p in pieces:
        covered |= _inside_convex(p, on_mesh, margin=1e-6)
    d_mh = np.where(covered, 0.0, d_mh)
    _, d_hm, _ = trimesh.proximity.closest_point(solid, on_hulls) if len(on_hulls) else (None, np.zeros(1), None)
    vol = solid.volume if solid.is_watertight and solid.volume > 0 else solid.convex_hull.volume
    return HullError(float(d_mh.mean()), float(d_mh.max()), float(np.mean(d_hm)), float(np.max(d_hm)),
                     float(sum(p.volume for p in pieces) / vol))


def _sample(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2 ** 31)))
    return np.asarray(pts)


def _plane_distance(hull: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    """Distance of points outside a convex piece to it, approximated by the largest face-plane distance (exact
    in front of a face, a lower bound near edges and corners)."""
    n = hull.face_normals
    d = (pts @ n.T) - np.einsum("ij,ij->i", n, hull.triangles[:, 0])
    return np.maximum(d.max(axis=1), 0.0)


def _inside_convex(hull: trimesh.Trimesh, pts: np.ndarray, margin: float) -> np.ndarray:
    n = hull.face_normals
    d = (pts @ n.T) - np.einsum("ij,ij->i", n, hull.triangles[:, 0])
    return (d < -margin).all(axis=1)
