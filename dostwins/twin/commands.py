"""``dostwins twin new`` (a scene file from a cell's parts) and ``dostwins twin check`` (does it build, render and
move; what is missing)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

DEFAULT_CHECK_OUT = Path("out") / "twin_check"


def add_commands(sub: argparse._SubParsersAction) -> None:
    from ..scene.spec import TableSpec
    from .motion import REACH_HEIGHT
    from .new import DEFAULT_FOLDER, MIN_COVERAGE
    from .parts import LAYOUT_SPACING

    t = TableSpec()
    q = sub.add_parser("twin", help="build a twin of a real cell (twin new NAME --robot R ...; twin check NAME)")
    tsub = q.add_subparsers(dest="twin_command", metavar="SUBCOMMAND", required=True)
    q = tsub.add_parser("new", help="write a scene file from a robot, a scan, imported objects and calibrations",
                        description="Write the scene NAME.toml of a real cell from its parts, each named in a comment "
                                    "saying where it came from: the robot; a scanned 3DGS .ply of the cell registered "
                                    "to the robot and split into per-body splats (as `dostwins splat import` does) "
                                    "into NAME_splats/ beside the scene; imported objects (`dostwins asset import`) "
                                    "placed on the table; camera calibration files (`dostwins calibrate camera`: "
                                    "fixed cameras as [[cameras]], cameras the robot carries under "
                                    "[robot.cameras.<name>]); the controller calibration and the appearance file. "
                                    "The scene is checked to load and build before it is written.",
                        epilog=f"Objects: [NAME=]ASSET[@X,Y[,YAW]], e.g. bunny, cube=bunny@0.05,-0.1,1.57 (metres on "
                               f"the table, its centre at 0,0, x towards the side away from the robot; radians); "
                               f"without a position, a row across the table through its centre, {LAYOUT_SPACING} m "
                               f"apart. Cameras: calibration files (the camera is the file's stem, or NAME=FILE) "
                               f"and/or a cameras.toml with one table per camera ([front] calibration = "
                               f"\"front.toml\", optional mode and background; paths relative to it). Without a "
                               f"fixed camera the scene gets a nominal 'front' one. Next: dostwins twin check NAME.")
    q.add_argument("name", help="the twin's name: the scene file NAME.toml (and `twin check NAME`)")
    q.add_argument("--robot", required=True, help="robot name (see `dostwins robots`)")
    q.add_argument("--scan", type=Path, help="a 3DGS .ply of the cell, the robot at --qpos (default: none: the "
                                             "cameras render meshes)")
    q.add_argument("--qpos", type=float, nargs="+", help="the robot's arm joint positions in the scan (default: home)")
    q.add_argument("--scale", type=float, help="a guess of metres per scan unit, to 10%% (default: searched)")
    q.add_argument("--margin", type=float, default=0.01,
                   help="max distance (m) of a gaussian from a body's surface to be bound to it (default: 0.01)")
    q.add_argument("--min-coverage", type=float, default=MIN_COVERAGE,
                   help=f"share of the robot's surface the registered scan must match, else the scan does not "
                        f"register (default: {MIN_COVERAGE})")
    q.add_argument("--objects", nargs="+", default=[], metavar="OBJ",
                   help="imported objects by asset name, [NAME=]ASSET[@X,Y[,YAW]] (default: none)")
    q.add_argument("--cameras", nargs="+", default=[], metavar="FILE",
                   help="camera calibration files ([NAME=]FILE) or a cameras.toml (default: a nominal front camera)")
    q.add_argument("--calibration", type=Path, help="the controller calibration file, `dostwins calibrate "
                                                    "controller --out` (default: none: the model's nominal drive)")
    q.add_argument("--appearance", type=Path, help="the appearance calibration file, `dostwins calibrate appearance "
                                                   "--out` (default: none)")
    q.add_argument("--table-size", type=float, nargs=2, metavar=("X", "Y"),
                   help=f"the table top's extent in metres (default: {t.size[0]} {t.size[1]})")
    q.add_argument("--table-height", type=float, help=f"the table top's height in metres (default: {t.height})")
    q.add_argument("--out", type=Path, help=f"folder of the scene file (default: {DEFAULT_FOLDER})")
    q.add_argument("--force", action="store_true", help="replace an existing scene file and its splats "
                                                        "(default: refused)")
    q.set_defaults(func=_new)

    q = tsub.add_parser("check", help="compile a twin, render every camera, sweep the robot, list what is missing",
                        description="Check a twin scene: it compiles; every camera (the scene's and the robot's) "
                                    "renders, to OUT/cameras/<camera>.png; the robot at home touches nothing but "
                                    "itself; each arm joint sweeps from home to its limits (the free interval and "
                                    "what it first touches: itself, the table, an object); the tool reaches the table "
                                    f"top ({REACH_HEIGHT * 100:g} cm above it) and the objects. Then what is missing "
                                    "(controller calibration, camera calibrations, collision hulls, scan splats or "
                                    "background, appearance), each a warning with the command that fixes it. Writes "
                                    "OUT/summary.html, one self-contained page.",
                        epilog="Exit status: 0 it builds and renders (warnings allowed); 2 it is unusable (it does "
                               "not build, or the robot at home is inside the table or an object: the errors say "
                               "which).")
    q.add_argument("scene", help="twin name (a scene under assets/scenes/) or a scene .toml path")
    q.add_argument("--out", type=Path, help=f"folder for the renders and summary.html (default: "
                                            f"{DEFAULT_CHECK_OUT}/<name>)")
    q.set_defaults(func=_check)


def _new(args: argparse.Namespace) -> int:
    from .new import new_twin

    command = "dostwins " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["twin"] else ""
    r = new_twin(args.name, args.robot, scan=args.scan, objects=args.objects, cameras=args.cameras,
                 calibration=args.calibration, appearance=args.appearance, out=args.out, force=args.force,
                 table_size=args.table_size, table_height=args.table_height, qpos=args.qpos, scale=args.scale,
                 margin=args.margin, min_coverage=args.min_coverage, command=command,
                 say=lambda line: print(f"twin new: {line}", file=sys.stderr, flush=True))
    for line in r.lines:
        print(line)
    return 0


def _check(args: argparse.Namespace) -> int:
    from ..cli import _scene_path
    from .check import check_twin
    from .html import write_summary

    path = _scene_path(args.scene)
    out = args.out if args.out is not None else DEFAULT_CHECK_OUT / path.stem
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    rep = check_twin(path, out)
    page = write_summary(out / "summary.html", rep)
    print(f"wrote {page}")
    if rep.errors:
        print(f"error: {path}: unusable ({len(rep.errors)} error{'s' * (len(rep.errors) != 1)}: "
              f"{rep.errors[0]})", file=sys.stderr)
        return 2
    return 0
