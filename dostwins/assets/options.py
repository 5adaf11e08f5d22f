"""What ``dostwins asset import`` takes: :class:`ImportOptions`, :class:`HullSettings` and :class:`MeshError`, apart
from the importers (no trimesh, no CoACD), so the command's parser reads its defaults without loading them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class MeshError(ValueError):
    """A mesh file that cannot be imported; the message names the file and what is wrong."""


@dataclass(frozen=True)
class HullSettings:
    threshold: float = 0.1  # concavity each piece may keep (CoACD's; 0.02 fine .. 0.2 coarse)
    max_hulls: int = -1  # -1: as many as the threshold needs ("auto"); 1: the convex hull, no CoACD
    resolution: int = 500  # CoACD's sampling resolution of the concavity measure
    mcts_nodes: int = 10
    mcts_iterations: int = 30
    mcts_max_depth: int = 2
    max_hull_vertices: int = 64  # per piece (MuJoCo keeps convex meshes small)
    solid_faces: int = 2000  # the solid is decimated to this many faces first (CoACD's time grows with faces)
    seed: int = 0


@dataclass
class ImportOptions:
    name: str
    scale: float = 1.0  # file units -> metres
    up: str = "z"  # the file's up axis
    density: float | None = None  # kg/m^3 (default 1000 unless mass is given)
    mass: float | None = None  # kg: the density follows from the volume
    faces: int = 20000  # visual face budget
    hulls: str = "auto"  # "auto" or a count
    threshold: float = HullSettings.threshold
    allow_open: bool = False  # import a mesh that is not closed (mass and inertia from its convex pieces)
    out: Path | None = None  # the objects folder (default assets/objects)
    force: bool = False  # replace an existing object folder
    preview: bool = True
    settle: bool = True  # tilt onto the nearest stable rest (mesh_import.stable_tilt)

    def hull_settings(self) -> HullSettings:
        if self.hulls == "auto":
            n = -1
        else:
            try:
                n = int(self.hulls)
            except ValueError:
                raise MeshError(f"--hulls: 'auto' or a count >= 1, got {self.hulls!r}") from None
            if n < 1:
                raise MeshError(f"--hulls: 'auto' or a count >= 1, got {self.hulls!r}")
        if not (0 < self.threshold < 1):
            raise MeshError(f"--threshold: in (0, 1), got {self.threshold}")
        return HullSettings(threshold=self.threshold, max_hulls=n)
