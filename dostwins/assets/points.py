"""``dostwins asset import --points CLOUD.ply``: a scanner's point cloud meshed first, then imported like a mesh.

Open3D estimates normals (neighbourhood radius from the point spacing), orients them outwards (away from the
cloud's centre, then consistently across neighbours), reconstructs a surface by screened Poisson and trims the
vertices where the reconstruction had few points behind it (the lowest ``TRIM_QUANTILE`` of the density and
``FAR_SPACINGS`` point spacings from any point), which removes the film Poisson stretches over unseen parts.
Point colours become vertex colours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from .mesh_import import MeshError
from .object_import import ImportOptions, ImportReport, import_mesh

MIN_POINTS = 200
POISSON_DEPTH = 8
TRIM_QUANTILE = 0.02
FAR_SPACINGS = 5.0  # trimmed vertices are also this many mean point spacings from every point


def mesh_from_points(path: str | Path, depth: int = POISSON_DEPTH, trim: float = TRIM_QUANTILE) -> trimesh.Trimesh:
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise MeshError(f"{path}: --points takes a .ply point cloud")
    if not path.is_file():
        raise MeshError(f"{path}: no such point cloud file")
    cloud = o3d.io.read_point_cloud(str(path))
    n = len(cloud.points)
    if n < MIN_POINTS:
        raise MeshError(f"{path}: {n} points: a point cloud needs at least {MIN_POINTS} to be meshed")
    pts = np.asarray(cloud.points)
    if not np.isfinite(pts).all():
        raise MeshError(f"{path}: points with NaN or infinite coordinates")
    spacing = float(np.mean(cloud.compute_nearest_neighbor_distance()))
    if not cloud.has_normals():
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=spacing * 4, max_nn=30))
        centre = pts.mean(axis=0)
        cloud.orient_normals_towards_camera_location(centre)
        cloud.normals = o3d.utility.Vector3dVector(-np.asarray(cloud.normals))  # away from the centre
        cloud.orient_normals_consistent_tangent_plane(10)
        normals = np.asarray(cloud.normals)
        if np.mean(np.einsum("ij,ij->i", normals, pts - centre)) < 0:  # keep them pointing out
            cloud.normals = o3d.utility.Vector3dVector(-normals)
    # one thread: the multi-threaded solve differs run to run (extents by ~1 mm); one scan, one mesh
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth, n_threads=1)
    density = np.asarray(density)
    if len(density) == 0:
        raise MeshError(f"{path}: Poisson reconstruction gave no surface")
    # trimmed where the surface has little support: low density and away from every scanned point (a scan seen
    # all round keeps its closed surface)
    from scipy.spatial import cKDTree

    far, _ = cKDTree(pts).query(np.asarray(mesh.vertices))
    mesh.remove_vertices_by_mask((density < np.quantile(density, trim)) & (far > FAR_SPACINGS * spacing))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(f) == 0:
        raise MeshError(f"{path}: nothing left of the Poisson surface after trimming")
    colours = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8) if mesh.has_vertex_colors() \
        else None
    out = trimesh.Trimesh(v, f, vertex_colors=colours, process=False)
    return out


def import_points(path: str | Path, opts: ImportOptions) -> ImportReport:
    """Mesh the cloud, then import that mesh (open surfaces allowed: trimming leaves holes where the scanner saw
    nothing, so mass and inertia may come from the convex pieces)."""
    mesh = mesh_from_points(path)
    opts.allow_open = True
    return import_mesh(path, opts, mesh=mesh, warnings=[],
                       source=f"{path} (point cloud, Poisson depth {POISSON_DEPTH})")
