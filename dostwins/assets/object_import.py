"""``dostwins asset import``: a mesh file (or a point cloud, through :mod:`dostwins.assets.points`) into an object
folder scenes load by name (layout: :mod:`dostwins.assets.objects`).

Steps: load and repair (:mod:`.mesh_import`), scale and turn z-up, recentre at the centre of mass, decimate the
visual mesh, convex pieces (:mod:`.hulls`, cached), mass and inertia, the MJCF fragment, ``meta.toml`` and a
preview. The folder is written beside the target and renamed into place, so a failed import leaves nothing.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from .hulls import HullError, convex_pieces, hull_error
from .mesh_import import (MeshError, RepairReport, decimate_visual, load_mesh, mean_colour, placement, repair,
                          stable_tilt, texture_image)
from .options import ImportOptions
from .objects import (FORMAT, FRAGMENT, HULL_DIR, META, PREVIEW, TEXTURE, VERSION, VISUAL, fragment_xml,
                      objects_root, toml_text)

DEFAULT_DENSITY = 1000.0  # kg/m^3, as scenes assume for objects without a mass
MAX_EXTENT_M = 2.0  # an object larger than this after scaling is most likely in millimetres: refused


@dataclass
class ImportReport:
    folder: Path
    repair: RepairReport
    mass: float
    density: float
    volume: float
    inertia: list[float]
    hull_count: int
    hull_error: HullError
    visual_faces: int
    cached_hulls: bool
    seconds: float
    extent: list[float]
    mass_from: str  # "mesh" or "hulls"
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        e = self.hull_error
        return self.repair.lines() + self.notes + [
            f"size: {' x '.join(f'{x * 1000:.1f}' for x in self.extent)} mm; visual mesh: {self.visual_faces} faces",
            f"mass {self.mass * 1000:.1f} g (density {self.density:.0f} kg/m^3, volume {self.volume * 1e6:.2f} cm^3, "
            f"from the {self.mass_from})",
            f"collision: {self.hull_count} convex hulls{' (cached)' if self.cached_hulls else ''}; off the mesh by "
            f"{e.hulls_to_mesh_mean * 1000:.2f} mm mean / {e.hulls_to_mesh_max * 1000:.2f} mm max, mesh uncovered by "
            f"{e.mesh_to_hulls_mean * 1000:.2f} / {e.mesh_to_hulls_max * 1000:.2f} mm, volume x{e.volume_ratio:.3f}",
            f"wrote {self.folder} in {self.seconds:.1f} s"]


def import_mesh(path: str | Path, opts: ImportOptions, mesh: trimesh.Trimesh | None = None,
                warnings: list[str] | None = None, source: str | None = None) -> ImportReport:
    """Import the mesh file ``path`` (or an already made ``mesh``, ``path`` then only names it)."""
    t0 = time.monotonic()
    path = Path(path)
    if opts.density is not None and opts.mass is not None:
        raise MeshError("give --density or --mass, not both")
    for what, v in (("--density", opts.density), ("--mass", opts.mass)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise MeshError(f"{what}: must be > 0, got {v}")
    settings = opts.hull_settings()
    folder = (objects_root() if opts.out is None else Path(opts.out)) / opts.name
    if not opts.name or "/" in opts.name or opts.name.startswith("."):
        raise MeshError(f"--name: {opts.name!r} must be a plain folder name")
    if folder.exists() and not opts.force:
        raise MeshError(f"{folder}: exists already (use --force to replace it)")
    if mesh is None:
        mesh, warnings = load_mesh(path)
    try:
        solid, rep = repair(mesh)
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from None
    rep.warnings += warnings or []
    if rep.nonmanifold_edges and not opts.allow_open:
        raise MeshError(f"{path}: not a manifold surface ({rep.nonmanifold_edges} edges shared by 3+ faces): fix the "
                        f"mesh, or import it with --allow-open (collision and mass then from its convex pieces)")
    if not rep.watertight and not opts.allow_open:
        raise MeshError(f"{path}: not closed ({rep.open_edges} open edges after filling small holes): fix the mesh, "
                        f"or import it with --allow-open (collision and mass then from its convex pieces)")
    matrix = placement(solid, opts.scale, opts.up)
    solid.apply_transform(matrix)
    visual = mesh.copy()
    visual.apply_transform(matrix)
    if rep.inverted:
        visual.invert()
    notes: list[str] = []
    extent = solid.extents
    if extent.max() > MAX_EXTENT_M:
        raise MeshError(f"{path}: {extent.max():.1f} m across after --scale {opts.scale}: is the file in mm or cm? "
                        f"(--scale 0.001 / 0.01)")
    if extent.min() <= 1e-5:
        raise MeshError(f"{path}: flat ({extent.min() * 1000:.3f} mm thick): a solid object has volume")
    pieces, cached = convex_pieces(solid, settings)
    if opts.settle:  # on the table it rests on its collision pieces: their stable face nearest its bottom
        tilt, degrees = stable_tilt(trimesh.util.concatenate(pieces), _com(solid, pieces, rep.watertight))
        if degrees > 0.05:
            rot = np.eye(4)
            rot[:3, :3] = tilt
            for m in [solid, visual, *pieces]:
                m.apply_transform(rot)
            notes.append(f"note: tilted {degrees:.1f} deg onto its nearest stable rest (--no-settle keeps --up)")
            extent = solid.extents
    if rep.watertight:
        body, mass_from = solid, "mesh"
    else:  # the union of the convex pieces stands in for the missing volume
        body, mass_from = trimesh.util.concatenate(pieces), "hulls"
        notes.append("note: the mesh is open: mass and inertia from its convex pieces")
    volume = float(body.volume)
    density = opts.mass / volume if opts.mass is not None else (opts.density or DEFAULT_DENSITY)
    body = body.copy()
    body.density = density
    mass = float(body.mass)
    com = np.asarray(body.center_mass)
    if mass_from == "hulls":  # recentre at the hulls' centre of mass too
        shift = np.eye(4)
        shift[:3, 3] = -com
        for m in [solid, visual, *pieces]:
            m.apply_transform(shift)
        body.apply_transform(shift)
    j = np.asarray(body.moment_inertia)  # about the centre of mass, in the object's axes
    inertia = [float(j[0, 0]), float(j[1, 1]), float(j[2, 2]), float(j[0, 1]), float(j[0, 2]), float(j[1, 2])]
    visual = decimate_visual(visual, opts.faces)
    err = hull_error(solid, pieces)
    rgba = mean_colour(visual)
    image = texture_image(visual)

    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / HULL_DIR).mkdir(parents=True)
    try:
        hull_files = []
        for i, p in enumerate(pieces):
            rel = f"{HULL_DIR}/hull_{i:03d}.obj"
            p.export(str(tmp / rel), file_type="obj", include_normals=False, include_color=False,
                     include_texture=False)
            hull_files.append(rel)
        texture = None
        if image is not None:
            image.convert("RGB").save(tmp / TEXTURE)
            texture = TEXTURE
        _write_visual_obj(visual, tmp / VISUAL, with_uv=texture is not None)
        (tmp / FRAGMENT).write_text(fragment_xml(opts.name, mass, inertia, hull_files, rgba, texture))
        meta = {
            "format": FORMAT, "version": VERSION, "name": opts.name, "source": source or str(path),
            "scale": float(opts.scale), "up": opts.up, "mass": mass, "density": float(density), "volume": volume,
            "inertia": inertia, "mass_from": mass_from, "rgba": rgba, "extent": [float(x) for x in extent],
            "watertight": rep.watertight, "visual_faces": int(len(visual.faces)), "hull_count": len(pieces),
        }
        tables = {
            "hull_error": {"hulls_to_mesh_mean_mm": err.hulls_to_mesh_mean * 1000,
                           "hulls_to_mesh_max_mm": err.hulls_to_mesh_max * 1000,
                           "mesh_to_hulls_mean_mm": err.mesh_to_hulls_mean * 1000,
                           "mesh_to_hulls_max_mm": err.mesh_to_hulls_max * 1000, "volume_ratio": err.volume_ratio},
            "hull_settings": {k: v for k, v in asdict(settings).items()},
            "repair": {k: v for k, v in asdict(rep).items() if k != "warnings"} | {"warnings": rep.warnings},
            "files": {"visual": VISUAL, "hulls": hull_files, "fragment": FRAGMENT}
            | ({"texture": texture} if texture else {}) | ({"preview": PREVIEW} if opts.preview else {}),
        }
        (tmp / META).write_text(toml_text(meta, tables))
        if opts.preview:
            from .preview import write_preview

            write_preview(tmp / FRAGMENT, tmp / PREVIEW)
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return ImportReport(folder, rep, mass, float(density), volume, inertia, len(pieces), err, int(len(visual.faces)),
                        cached, time.monotonic() - t0, [float(x) for x in extent], mass_from, notes)


def _com(solid: trimesh.Trimesh, pieces: list[trimesh.Trimesh], closed: bool) -> np.ndarray:
    return np.asarray(solid.center_mass if closed else trimesh.util.concatenate(pieces).center_mass)


def _write_visual_obj(mesh: trimesh.Trimesh, path: Path, with_uv: bool) -> None:
    """The visual mesh as OBJ: positions (with vertex colours when it has them), UVs when textured, faces."""
    v = np.asarray(mesh.vertices)
    lines = ["# dostwins asset import: visual mesh (object frame, metres)"]
    colours = mesh.visual.vertex_colors if mesh.visual.kind == "vertex" else None
    if colours is not None:
        c = np.asarray(colours, dtype=np.float64)[:, :3] / 255
        lines += [f"v {a:.7g} {b:.7g} {z:.7g} {r:.4g} {g:.4g} {bl:.4g}" for (a, b, z), (r, g, bl) in zip(v, c)]
    else:
        lines += [f"v {a:.7g} {b:.7g} {z:.7g}" for a, b, z in v]
    f = np.asarray(mesh.faces) + 1
    if with_uv:
        uv = np.asarray(mesh.visual.uv)
        lines += [f"vt {a:.7g} {b:.7g}" for a, b in uv]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
