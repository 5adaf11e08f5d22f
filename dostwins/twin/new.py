"""``dostwins twin new``: a scene file from a cell's parts (robot, scan, imported objects, calibrations).

The scene is written as text (TOML, with a comment on each part saying where it came from) after it has been
checked to load and build exactly as ``load_scene`` and ``Scene`` will read it. The scan, when given, is
registered to the robot and split into per-body splats by the splat import (dostwins.render.scan_import) into
``<scene folder>/<name>_splats/``; it is imported into a temporary folder first, so a scan that does not register
leaves nothing behind. What the scene gets that the parts do not say:

- the table: ``--table-size`` / ``--table-height`` (defaults: dostwins.scene.spec.TableSpec);
- objects without a position: a row across the table (dostwins.twin.parts.default_layout);
- no fixed camera given: one nominal ``front`` camera (uncalibrated: ``twin check`` says so);
- with a scan, fixed cameras render in ``splat`` mode unless cameras.toml says otherwise.
"""

from __future__ import annotations

import datetime
import re
import shlex
import shutil
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..assets import REPO_ASSETS
from ..assets.objects import toml_value
from ..robots.calibration import Calibration
from ..robots.registry import get_robot
from ..scene.appearance import Appearance
from ..render.scan_import import MIN_COVERAGE
from ..scene.build import Scene
from ..scene.paths import scene_path_text
from ..scene.spec import TableSpec, scene_from_dict
from .parts import CameraPart, PlacedObject, default_layout, parse_cameras, parse_object

DEFAULT_FOLDER = REPO_ASSETS / "scenes"
NOMINAL_FRONT = {"size": [224, 224], "fovy": 55.0, "pos": [0.9, 0.0, 1.35], "lookat": [0.0, 0.0, 0.75]}
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass
class NewTwin:
    """What ``new_twin`` wrote and found."""

    path: Path
    text: str
    lines: list[str] = field(default_factory=list)  # what the command prints
    splat_folder: Path | None = None


def splat_folder(scene_path: Path) -> Path:
    return scene_path.parent / f"{scene_path.stem}_splats"


def _cal_note(c: CameraPart) -> str:
    f = c.fields
    what = f"{f['size'][0]}x{f['size'][1]}" if "size" in f else "size from the scene"
    if "intrinsics" in f:
        what += ", fx {:.1f} fy {:.1f} cx {:.1f} cy {:.1f} px".format(*f["intrinsics"])
    what += ", pose" if "pos" in f else ", no pose (the robot model's)"
    return what


def compose(name: str, robot: str, objects: list[PlacedObject], cameras: list[CameraPart], folder: Path,
            table: TableSpec, calibration: Path | None, appearance: Path | None, splat_entries: list[tuple[str, str]],
            scan_note: list[str], command: str, check: str) -> str:
    """The scene file's text (``check``: how ``twin check`` names it)."""
    v = toml_value
    p = lambda path: v(scene_path_text(path, folder))  # noqa: E731
    out = [f"# {name}: a twin of a cell, written by `dostwins twin new` on {datetime.date.today().isoformat()}:",
           f"#   {command}", f"# check it: dostwins twin check {check}", "", f"name = {v(name)}"]
    if appearance is not None:
        out.append(f"appearance = {p(appearance)}  # appearance calibration (dostwins calibrate appearance)")
    out += ["", "[table]  # " + ("--table-size / --table-height"), f"size = {v(list(table.size))}",
            f"height = {v(float(table.height))}", "", "[robot]", f"name = {v(robot)}  # the robot registry "
            f"(`dostwins robots`); base at the robot's own offset from the table's centre"]
    if calibration is not None:
        out.append(f"calibration = {p(calibration)}  # controller calibration (dostwins calibrate controller)")
    for c in (c for c in cameras if c.robot):
        key = c.name if re.match(r"^[A-Za-z0-9_-]+$", c.name) else v(c.name)
        out += ["", f"[robot.cameras.{key}]  # a camera {robot} carries; {_cal_note(c)}",
                f"calibration = {p(c.calibration)}  # camera calibration (dostwins calibrate camera)"]
    for o in objects:
        meta = o.asset.meta
        src = scene_path_text(o.asset.folder, folder)
        out += ["", f"[[objects]]  # imported object {src} (dostwins asset import): {len(o.asset.hulls)} "
                    f"hulls, {o.asset.mass:.4g} kg", f"name = {v(o.name)}", f"asset = {v(o.asset.name)}",
                f"pos = {v([float(x) for x in o.pos])}  # {o.placed_by}"]
        if o.yaw:
            out.append(f"euler = {v([0.0, 0.0, float(o.yaw)])}")
        if meta.get("source"):
            out[-1 if not o.yaw else -2] += f"; mesh from {meta['source']}"
    fixed = [c for c in cameras if not c.robot]
    for c in fixed:
        mode = c.mode or ("splat" if splat_entries else "mesh")
        out += ["", f"[[cameras]]  # {_cal_note(c)}" + (f"; listed in {c.listed_in}" if c.listed_in else ""),
                f"name = {v(c.name)}", f"calibration = {p(c.calibration)}  # camera calibration (dostwins calibrate "
                                       f"camera)", f"mode = {v(mode)}"]
        if c.background is not None:
            out.append(f"background = {p(c.background)}  # green-screen photo of the empty cell")
    if not fixed:
        out += ["", "[[cameras]]  # nominal: no --cameras for a fixed camera (uncalibrated; twin check says so)",
                f"name = {v('front')}"] + [f"{k} = {v(x)}" for k, x in NOMINAL_FRONT.items()]
        out.append(f"mode = {v('splat' if splat_entries else 'mesh')}")
    if splat_entries:
        out += [""] + [f"# {line}" for line in scan_note]
        for path, body in splat_entries:
            out += ["[[splats]]", f"path = {v(path)}", f"body = {v(body)}", ""]
    return "\n".join(out).rstrip() + "\n"


def _build(text: str, path: Path) -> Scene:
    """The scene the text describes, loaded and built as ``load_scene(path)`` and ``Scene`` will."""
    return Scene(scene_from_dict(tomllib.loads(text), str(path), folder=path.parent.resolve()))


def new_twin(name: str, robot: str, *, scan: Path | None = None, objects: list[str] = (),
             cameras: list[str] = (), calibration: Path | None = None, appearance: Path | None = None,
             out: Path | None = None, force: bool = False, table_size: list[float] | None = None,
             table_height: float | None = None, qpos: list[float] | None = None, scale: float | None = None,
             margin: float = 0.01, min_coverage: float = MIN_COVERAGE, command: str = "",
             say: Callable[[str], None] | None = None) -> NewTwin:
    """Write the scene ``<out>/<name>.toml`` (``out`` default assets/scenes) from the parts; see the module
    docstring. Errors (ValueError, FileNotFoundError) are one line naming the argument or file at fault."""
    if not NAME.match(name):
        raise ValueError(f"twin name {name!r}: letters, digits, '_', '-', '.' only (it becomes the file name)")
    spec = get_robot(robot)  # KeyError naming the robots there are
    folder = Path(out) if out is not None else DEFAULT_FOLDER
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--out {folder}: not a folder")
    path = folder / f"{name}.toml"
    splats_to = splat_folder(path)
    if not force:
        for p in (path, splats_to if scan is not None else None):
            if p is not None and p.exists():
                raise ValueError(f"{p}: exists; pass --force to replace it")
    table = TableSpec()
    if table_size is not None:
        table.size = [float(x) for x in table_size]
    if table_height is not None:
        table.height = float(table_height)
    if calibration is not None:
        if not Path(calibration).is_file():
            raise FileNotFoundError(f"--calibration {calibration}: no such file")
        Calibration.load(calibration, spec)  # a one-line error for another robot's file or a bad field
    if appearance is not None:
        if not Path(appearance).is_file():
            raise FileNotFoundError(f"--appearance {appearance}: no such file")
        Appearance.load(appearance)
    if scan is not None and not Path(scan).is_file():
        raise FileNotFoundError(f"--scan {scan}: no such file")
    taken: set[str] = set()
    placed = [parse_object(a, taken) for a in objects]
    default_layout(placed, table.size)
    cams = parse_cameras(list(cameras), spec)
    cmd = command or f"dostwins twin new {name} --robot {robot}"
    check = shlex.quote(str(path)) if out is not None else name
    args = dict(name=name, robot=robot, objects=placed, cameras=cams, folder=folder, table=table,
                calibration=None if calibration is None else Path(calibration),
                appearance=None if appearance is None else Path(appearance), command=cmd, check=check)
    text = compose(**args, splat_entries=[], scan_note=[])
    scene = _build(text, path)  # the parts build together before a scan is registered to them
    lines: list[str] = []
    entries: list[tuple[str, str]] = []
    if scan is not None:
        entries, note, lines = _import_scan(Path(scan), scene, splats_to, qpos, scale, margin, min_coverage, say)
        text = compose(**args, splat_entries=entries, scan_note=note)
        _build(text, path)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    n_cal = sum(1 for c in cams)
    lines.append(f"wrote {path}: {robot}, {len(placed)} object{'s' * (len(placed) != 1)}"
                 + (f" ({', '.join(o.name for o in placed)})" if placed else "")
                 + f", {n_cal} calibrated camera{'s' * (n_cal != 1)}"
                 + (", controller calibration" if calibration else ", no controller calibration")
                 + (", appearance" if appearance else ", no appearance")
                 + (f", {len(entries)} splat groups" if entries else ", no scan"))
    lines.append(f"next: dostwins twin check {check}")
    return NewTwin(path, text, lines, splats_to if entries else None)


def _import_scan(scan: Path, scene: Scene, splats_to: Path, qpos: list[float] | None, scale: float | None,
                 margin: float, min_coverage: float, say: Callable[[str], None] | None
                 ) -> tuple[list[tuple[str, str]], list[str], list[str]]:
    """The splat import (dostwins.render.scan_import) into a temporary folder, refused when the scan does not
    register; then moved to ``splats_to``. Returns the [[splats]] entries (path, body), the scene's comment lines
    and the lines to print."""
    from ..geometry import rotation_angle
    from ..render.scan_import import ScanRegistrationError, import_scan

    splats_to.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{splats_to.name}.", dir=splats_to.parent))
    try:
        try:
            r = import_scan(scan, scene, tmp, qpos=qpos, scale=scale, margin=margin, say=say,
                            min_coverage=min_coverage)
        except ScanRegistrationError as e:
            raise ValueError(f"--scan {e}") from None
        g = r.registration
        (tmp / "splats.toml").unlink(missing_ok=True)  # its paths name the temporary folder; the scene has them
        if splats_to.exists():
            shutil.rmtree(splats_to)
        tmp.rename(splats_to)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    entries = []
    for body, f in sorted(r.files.items(), key=lambda kv: kv[0] != "world"):
        p = (splats_to / Path(f).name).resolve()
        try:
            rel = p.relative_to(REPO_ASSETS).as_posix()
        except ValueError:
            rel = str(p)
        entries.append((rel, body))
    coverage = float(g.info.get("coarse_fitness", g.fitness))
    rot = float(np.degrees(rotation_angle(g.R)))
    reg = (f"scale {g.scale:.5f}, rotation {rot:.2f} deg, translation {np.round(g.t, 4).tolist()} m, robot surface "
           f"matched {coverage:.0%}, fitness {g.fitness:.3f}, rmse {g.rmse * 1000:.2f} mm")
    note = [f"scan {scan.resolve()} registered to the robot (dostwins splat import): {reg}",
            f"split by body into {splats_to}: {sum(r.counts.values())} gaussians in {len(r.counts)} groups "
            f"(paths relative to assets/ when under it)"]
    lines = [f"registered {scan}: {reg}"]
    lines += [f"  {n:8d} gaussians -> {splats_to / Path(r.files[b]).name} ({b})"
              for b, n in sorted(r.counts.items(), key=lambda kv: -kv[1])]
    return entries, note, lines
