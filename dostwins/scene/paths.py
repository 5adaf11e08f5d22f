"""Where the files a scene names are: calibration paths resolved to absolute ones, by one rule.

A relative path is looked up in the folder it was written in (the scene file's folder; the working directory
for a scene built in Python or a path given as an argument), then under the repository root, so a lab's scene
works from any working directory with its calibration files beside it, and ``calibration/panda/...`` paths
into this repository work from any scene. The first that exists wins; if none does, the error names the scene,
the field and every path tried. Absolute paths are used as they are.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from ..assets import REPO_ASSETS
from .spec import SceneError, SceneSpec

REPO = REPO_ASSETS.parent


def find_file(path: str | Path, folder: Path, where: str) -> Path:
    """The absolute path of the file ``path`` names, written in ``folder``; ``where`` (scene and field) names it
    in the error when there is none."""
    p = Path(path).expanduser()
    tried = [p] if p.is_absolute() else list(dict.fromkeys([Path(folder) / p, REPO / p]))
    for candidate in tried:
        if candidate.is_file():
            return candidate.absolute()
    raise SceneError(f"{where}: no file {str(path)!r} (tried {', '.join(str(t) for t in tried)})")


def resolve_paths(spec: SceneSpec) -> SceneSpec:
    """``spec`` with every calibration path (and background photo) it names made absolute (spec.folder, else the
    working directory, then the repository root)."""
    folder = Path(spec.folder) if spec.folder else Path.cwd()
    w = spec.source

    def find(path: str | None, field: str) -> str | None:
        return None if path is None else str(find_file(path, folder, f"{w}: {field}"))

    robot = replace(spec.robot, calibration=find(spec.robot.calibration, "robot.calibration"),
                    cameras={k: replace(c, calibration=find(c.calibration, f"robot.cameras.{k}.calibration"))
                             for k, c in spec.robot.cameras.items()})
    cameras = [replace(c, calibration=find(c.calibration, f"cameras[{i}].calibration"),
                       background=find(c.background, f"cameras[{i}].background"))
               for i, c in enumerate(spec.cameras)]
    return replace(spec, robot=robot, cameras=cameras, appearance=find(spec.appearance, "appearance"))


def scene_path_text(path: Path, scene_folder: Path) -> str:
    """How the scene file names ``path`` so that the scene's rule (its folder, then the repository root:
    :func:`find_file`) finds it: relative to the scene's folder when under it, else to the repository root
    when under it, else absolute."""
    p = path.absolute()
    for root in (scene_folder.absolute(), REPO):
        try:
            return p.relative_to(root).as_posix()
        except ValueError:
            continue
    return os.fspath(p)
