"""``dostwins asset import`` (a mesh or a point cloud -> ``assets/objects/<name>/``) and ``dostwins robot import``
(a URDF -> ``assets/robots/<name>/``, registered as a robot)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .options import HullSettings


def add_commands(sub: argparse._SubParsersAction) -> None:
    from .options import ImportOptions

    d = ImportOptions(name="")
    q = sub.add_parser("asset", help="import scanned objects (dostwins asset import MESH --name NAME)")
    asub = q.add_subparsers(dest="asset_command", required=True)
    q = asub.add_parser("import", help="a mesh file (or --points CLOUD.ply) into assets/objects/NAME/",
                        description="Load OBJ/PLY/STL/GLB/GLTF with trimesh, repair it (merge vertices, drop "
                                    "degenerate and duplicate faces, fill small holes), scale it, turn it z-up, "
                                    "tilt it onto its nearest stable rest, recentre it at its centre of mass, "
                                    "decimate the visual mesh, decompose the collision shape into convex hulls "
                                    "(CoACD, cached by content), compute mass and inertia and write the object "
                                    "folder a scene names with asset = \"NAME\".")
    q.add_argument("mesh", type=Path, nargs="?", help="the mesh file (OBJ, PLY, STL, GLB, GLTF); omit with --points")
    q.add_argument("--points", type=Path, help="a point cloud .ply instead: meshed first (Open3D normals + Poisson, "
                                               "trimmed by density) (default: none)")
    q.add_argument("--name", required=True, help="the object's name: its folder under assets/objects/")
    q.add_argument("--scale", type=float, default=d.scale, help=f"file units to metres (default {d.scale}; 0.001 "
                                                                 f"for millimetres)")
    q.add_argument("--up", default=d.up, help=f"the file's up axis, turned to +z: x, y, z, -x, -y, -z (default {d.up})")
    m = q.add_mutually_exclusive_group()
    m.add_argument("--density", type=float, help="kg/m^3 (default 1000 unless --mass is given)")
    m.add_argument("--mass", type=float, help="kg: the density follows from the volume (default: from --density)")
    q.add_argument("--faces", type=int, default=d.faces, help=f"face budget of the visual mesh (default {d.faces})")
    q.add_argument("--hulls", default=d.hulls, help=f"convex hulls of the collision shape: auto or a count "
                                                     f"(1: the convex hull) (default {d.hulls})")
    q.add_argument("--threshold", type=float, default=HullSettings.threshold,
                   help=f"CoACD concavity threshold: smaller is tighter and slower (default {HullSettings.threshold})")
    q.add_argument("--allow-open", action="store_true", help="import a mesh that is not closed or not manifold: "
                                                             "mass and inertia then from its convex hulls "
                                                             "(default: refused)")
    q.add_argument("--no-settle", action="store_true", help="keep the --up orientation exactly instead of tilting "
                                                            "the object onto its nearest stable rest (default: tilt)")
    q.add_argument("--out", type=Path, help="the objects folder (default: assets/objects)")
    q.add_argument("--force", action="store_true", help="replace an existing object folder (default: refused)")
    q.add_argument("--no-preview", action="store_true", help="skip preview.png (default: rendered)")
    q.set_defaults(func=_asset_import)

    q = sub.add_parser("robot", help="import robots (dostwins robot import URDF --name NAME)")
    rsub = q.add_subparsers(dest="robot_command", required=True)
    q = rsub.add_parser("import", help="a URDF (meshes, joint limits, a gripper TOML beside it) into the registry",
                        description="Read a URDF with yourdfpy (package:// and relative mesh paths resolved), write an "
                                    "MJCF model with its meshes under assets/robots/NAME/ and register it as robot "
                                    "NAME. The gripper, tool site and home pose come from a small TOML beside the URDF "
                                    "(<urdf stem>.gripper.toml, or --gripper).")
    q.add_argument("urdf", type=Path, help="the URDF file")
    q.add_argument("--name", required=True, help="the robot's registry name (its folder under assets/robots/)")
    q.add_argument("--gripper", type=Path, help="the gripper TOML (default: <urdf stem>.gripper.toml beside the URDF)")
    q.add_argument("--out", type=Path, help="the robots folder (default: assets/robots)")
    q.add_argument("--force", action="store_true", help="replace an existing robot folder (default: refused)")
    q.set_defaults(func=_robot_import)


def _asset_import(args: argparse.Namespace) -> int:
    from .object_import import ImportOptions, import_mesh

    opts = ImportOptions(name=args.name, scale=args.scale, up=args.up, density=args.density, mass=args.mass,
                         faces=args.faces, hulls=args.hulls, threshold=args.threshold, allow_open=args.allow_open,
                         out=args.out, force=args.force, preview=not args.no_preview,
                         settle=not args.no_settle)
    if (args.mesh is None) == (args.points is None):
        raise ValueError("asset import: give a mesh file or --points CLOUD.ply (one of them)")
    if args.points is not None:
        from .points import import_points

        report = import_points(args.points, opts)
    else:
        report = import_mesh(args.mesh, opts)
    print("\n".join(report.lines()))
    return 0


def _robot_import(args: argparse.Namespace) -> int:
    from .urdf_import import import_urdf

    report = import_urdf(args.urdf, args.name, gripper=args.gripper, out=args.out, force=args.force)
    print("\n".join(report.lines()))
    return 0
