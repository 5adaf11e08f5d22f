"""A scanned splat -> a twin's appearance: register, segment, split by body, write the scene entries.

The scan (a 3DGS ``.ply`` of the real cell, in its own frame and scale) shows the robot at a known joint
configuration. Its centres are registered to the robot's surface in the sim (similarity transform),
every gaussian is labelled with the body it lies on (robot links, objects) or the world (background),
and each group is written in its body's own frame as ``<out>/<body>.ply``, with the ``[[splats]]``
entries a scene file needs in ``<out>/splats.toml``.
"""

from __future__ import annotations

from collections.abc import Callable

from dataclasses import dataclass
import time
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from ..assets import REPO_ASSETS
from ..geometry import rotation_angle
from ..robots.spec import ROBOT_PREFIX
from .binding import SplatBinding
from .meshsplat import sample_surfaces
from .splats import read_ply, write_ply

if TYPE_CHECKING:
    from ..scene.build import Scene
    from .registration import Registration


@dataclass
class ImportResult:
    registration: Registration
    counts: dict[str, int]  # body name -> gaussians
    files: dict[str, Path]  # body name -> .ply written
    toml: Path


def robot_bodies(model: mujoco.MjModel) -> list[int]:
    return [b for b in range(model.nbody) if (model.body(b).name or "").startswith(ROBOT_PREFIX)]


MIN_COVERAGE = 0.3  # a scan registers when at least this share of the robot's surface finds it (coarse fitness)


class ScanRegistrationError(ValueError):
    """A scan that does not register to the scene's robot (bad input, a one-line error)."""


def import_scan(scan_path: str | Path, scene: Scene, out: str | Path, qpos: np.ndarray | None = None,
                scale: float | None = None, margin: float = 0.01, spacing: float = 0.004,
                say: Callable[[str], None] | None = None, min_coverage: float = MIN_COVERAGE) -> ImportResult:
    """Register ``scan_path`` to ``scene``'s robot (at ``qpos``, default home) and write the bound groups.
    ``say`` gets one line as each stage starts (registration takes tens of seconds on a large scan). A scan that
    does not register (no consistent match, or less than ``min_coverage`` of the robot's surface matched) is a
    :class:`ScanRegistrationError` and nothing is written."""
    from .registration import register, segment  # Open3D: only when a scan is imported

    t0 = time.monotonic()

    def stage(text: str) -> None:
        if say is not None:
            say(f"[{time.monotonic() - t0:5.1f} s] {text}")

    stage(f"reading {Path(scan_path).name}")
    scan = read_ply(scan_path)
    data = scene.nominal_data()
    if qpos is not None:
        scene.binding.set_home(data, np.asarray(qpos, np.float64))
        mujoco.mj_forward(scene.model, data)
    robot = robot_bodies(scene.model)
    stage(f"sampling the robot's surfaces every {spacing * 1000:g} mm")
    pts, _ = sample_surfaces(scene.model, spacing, bodies=robot).in_world(data)
    stage(f"registering {len(scan)} gaussians to {len(pts)} robot points (global match, then scaled ICP)")
    try:
        reg = register(scan.means, pts, scale=scale)
    except RuntimeError as e:  # Open3D's global match found no consistent hypothesis
        raise ScanRegistrationError(f"{scan_path}: does not register to {scene.robot.name} ({e}); is the robot in "
                                    f"the scan, at --qpos (default home)? a --scale guess helps") from None
    coverage = float(reg.info.get("coarse_fitness", reg.fitness))
    if coverage < min_coverage:
        raise ScanRegistrationError(f"{scan_path}: does not register to {scene.robot.name}: {coverage:.0%} of the "
                                    f"robot's surface matched (needs {min_coverage:.0%}); is the robot in the scan, "
                                    f"at --qpos (default home)?")
    stage(f"registered (fitness {reg.fitness:.3f}); labelling the gaussians by body")
    world = reg.apply(scan)
    labels = segment(world, scene.model, data, margin=margin)
    stage("writing the groups")
    names = tuple(scene.model.body(b).name or f"body{b}" for b in range(scene.model.nbody))
    names = ("world",) + names[1:]
    binding = SplatBinding.from_world(scene.model, data, world, labels)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files, counts, entries = {}, {}, []
    for b in np.unique(binding.body_ids):
        group = binding.local.subset(np.flatnonzero(binding.body_ids == b))
        name = names[int(b)]
        path = write_ply(group, out / (name.replace("/", "_") + ".ply"))
        files[name], counts[name] = path, len(group)
        try:
            rel = path.resolve().relative_to(REPO_ASSETS)
        except ValueError:
            rel = path.resolve()
        entries.append(f'[[splats]]\npath = "{rel}"\nbody = "{name}"\n')
    toml = out / "splats.toml"
    header = (f"# from {Path(scan_path).name}: scale {reg.scale:.5f}, rotation {np.degrees(rotation_angle(reg.R)):.2f} "
              f"deg, translation {np.round(reg.t, 4).tolist()} m, fitness {reg.fitness:.3f}\n"
              f"# paste these into the scene file (paths are relative to assets/ when the files are under it)\n")
    toml.write_text(header + "\n".join(entries))
    return ImportResult(reg, counts, files, toml)
