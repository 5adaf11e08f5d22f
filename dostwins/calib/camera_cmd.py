"""``dostwins board`` (the calibration board to print) and ``dostwins calibrate camera`` (a camera's calibration
file from pictures of it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .board import DEFAULT_BOARD
from .outputs import check_output

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_DPI = 300


def add_board(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser("board", help="write the calibration board to print (a ChArUco board PNG)",
                       description="Write the ChArUco board `dostwins calibrate camera` detects, as a PNG to print. "
                                   "The PNG carries its dpi (it prints at its size at 100% scale) and the board "
                                   "spec; the terminal says the paper size. Measure a printed square: if it is not "
                                   "the spec's side, give the measured one to calibration (--board ...,square=M).",
                       epilog=f"A board spec is charuco:COLSxROWS,square=M,marker=M,dict=NAME[,legacy=true]: squares "
                              f"along x and y, the side of a square and of a marker in metres, an ArUco dictionary "
                              f"(4X4_50, 5X5_100, ..., APRILTAG_36H11). Default: {DEFAULT_BOARD} (A4 landscape).")
    q.add_argument("--out", type=Path, required=True, help="PNG to write")
    q.add_argument("--board", default=DEFAULT_BOARD, help=f"board spec (default: {DEFAULT_BOARD})")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--dpi", type=float, help=f"printer resolution: the image is drawn so that a square prints at "
                                             f"the spec's side at this dpi (default: {DEFAULT_DPI})")
    g.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help="instead of --dpi: the largest board image that fits W x H pixels (width then height; the "
                        "printed size is then yours to measure)")
    q.add_argument("--margin", type=float, help="white border around the squares, metres (default: 0.005)")
    q.set_defaults(func=_board)


def _board(args: argparse.Namespace) -> int:
    from .board import parse_board, printed_board, write_board_png

    spec = parse_board(args.board)
    dpi = None if args.size else (args.dpi or DEFAULT_DPI)
    printed = printed_board(spec, dpi=dpi, size=tuple(args.size) if args.size else None, margin=args.margin)
    if not args.out.suffix.lower() == ".png":
        raise ValueError(f"--out {args.out}: the board is written as a .png")
    check_output(args.out, "--out")
    write_board_png(printed, spec, args.out)
    h, w = printed.image.shape
    pw, ph = printed.paper_mm
    fits = f"fits {printed.fits} landscape" if printed.fits else "larger than A3: print it on a plotter"
    print(f"board {spec.text}: {spec.columns}x{spec.rows} squares of {spec.square * 1000:g} mm, markers "
          f"{spec.marker * 1000:g} mm (ArUco {spec.dictionary})")
    print(f"{args.out}: {w}x{h} px at {printed.dpi:g} dpi; print at 100% scale (no 'fit to page'): "
          f"{pw:.1f} x {ph:.1f} mm ({fits}), a square {printed.square_mm:.2f} mm")
    print(f"glue it flat on a rigid plate; measure a square: if it is not {spec.square * 1000:g} mm, calibrate "
          f"with --board {spec.text.replace(f'square={spec.square:g}', 'square=<measured metres>')}")
    return 0


def add_camera(sub: argparse._SubParsersAction) -> None:
    from .camera_options import DEFAULT_TERMS, DISTORTION_TERMS, MIN_IMAGES

    q = sub.add_parser("camera", help="a camera's intrinsics, distortion and (with robot states) pose, from pictures "
                                      "of the board",
                       description="Calibrate one camera from its pictures of the ChArUco board (`dostwins board`): "
                                   "intrinsics and distortion (OpenCV), and with --robot-states the camera's pose by "
                                   "hand-eye calibration: a fixed camera with the board held by the gripper "
                                   "(eye-to-hand: the pose in the scene's world frame with --scene, else in the "
                                   "robot's base frame), or a camera the robot carries (--camera wrist) with the "
                                   "board lying still (eye-in-hand: the pose in the frame of the body carrying it). "
                                   "Writes OUT, a camera calibration file a scene names ([[cameras]] calibration = "
                                   "\"...\", or [robot.cameras.wrist] calibration = \"...\"), and OUT's "
                                   "<stem>.fit.json: every picture's reprojection error and those not used.",
                       epilog=f"Pictures where the board is not found (or with too few corners, or far worse than "
                              f"the others) are listed and left out; fewer than {MIN_IMAGES} usable is an error. "
                              f"Take 15-30 pictures: the board near the image's edges and corners, tilted up to "
                              f"~45 degrees each way, and (for hand-eye) the wrist turned about different axes. "
                              f"--robot-states is a CSV with one row per picture: image,<joint names> (radians, "
                              f"e.g. image,joint1,...,joint7 for the Panda; the twin's forward kinematics gives the "
                              f"tool pose) or image,x,y,z,qw,qx,qy,qz (the tool centre point in the base frame, "
                              f"metres). Exit status 2 on bad input (a one-line error naming the file, row or "
                              f"picture).")
    q.add_argument("images", nargs="+", type=Path, metavar="IMAGES",
                   help=f"pictures of the board ({', '.join(IMAGE_SUFFIXES)}), or folders of them; all of one camera "
                        f"at one resolution")
    q.add_argument("--board", default=DEFAULT_BOARD, help=f"the board in the pictures (default: {DEFAULT_BOARD})")
    q.add_argument("--out", type=Path, required=True,
                   help="calibration file to write, e.g. calibration/<cell>/front.toml (and <stem>.fit.json)")
    q.add_argument("--robot-states", type=Path, metavar="CSV",
                   help="the robot's state in each picture: with it, the camera's pose (hand-eye); needs --robot or "
                        "--scene (default: none, intrinsics only)")
    q.add_argument("--robot", help="robot name for the joint columns' forward kinematics (default: the scene's robot)")
    q.add_argument("--scene", help="the cell's scene (name under assets/scenes/ or a .toml path): its robot, and the "
                                   "world frame a fixed camera's pose is written in (default: none: the robot's "
                                   "base frame)")
    q.add_argument("--camera", help="which camera took the pictures: a camera the robot carries (wrist, or its name in "
                                    "the robot model) makes it eye-in-hand; any other name is a fixed camera (default: "
                                    "a fixed camera)")
    q.add_argument("--distortion-terms", type=int, default=DEFAULT_TERMS, choices=DISTORTION_TERMS,
                   help=f"OpenCV coefficients fitted: 0 none, 2 k1 k2, 4 + p1 p2, 5 + k3, 8 the rational model "
                        f"(default: {DEFAULT_TERMS})")
    q.set_defaults(func=_camera)


def image_files(paths: list[Path]) -> list[Path]:
    """The pictures named on the command line, folders expanded to their image files (sorted by name)."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
            if not found:
                raise FileNotFoundError(f"{p}: no pictures in the folder ({', '.join(IMAGE_SUFFIXES)})")
            out += found
        else:
            out.append(p)
    return out


def _camera(args: argparse.Namespace) -> int:
    from ..robots.registry import get_robot
    from .board import parse_board
    from .camera import calibrate_camera, rms
    from .handeye import read_robot_states
    from .mounts import camera_mount, robot_camera_body
    from .transforms import from_pos_quat

    board = parse_board(args.board)
    if args.out.suffix != ".toml":
        raise ValueError(f"--out {args.out}: a camera calibration file is a .toml (e.g. calibration/<cell>/front.toml)")
    check_output(args.out, "--out")
    images = image_files(args.images)
    states = mount = None
    if args.robot_states is not None or args.robot is not None or args.scene is not None:
        if args.robot_states is None:
            raise ValueError("--robot and --scene are for hand-eye: give --robot-states too")
        T_world_base, scene_name = None, None
        if args.scene is not None:
            from ..cli import _scene_path
            from ..scene.build import Scene
            from ..scene.spec import load_scene

            scene = Scene(load_scene(_scene_path(args.scene)))
            if args.robot is not None and args.robot != scene.robot.name:
                raise ValueError(f"--robot {args.robot}: the scene {args.scene}'s robot is {scene.robot.name}")
            robot, T_world_base, scene_name = scene.robot, from_pos_quat(scene.base_pos, scene.base_quat), args.scene
            fixed = [c.name for c in scene.spec.cameras]
            if args.camera is not None and args.camera not in fixed and robot_camera_body(robot, args.camera) is None:
                carried = ", ".join(robot.wrist_cameras) or "none"
                raise ValueError(f"--camera {args.camera}: not a camera of scene {args.scene} (its cameras: "
                                 f"{', '.join(fixed) or 'none'}; the robot's: {carried})")
        elif args.robot is not None:
            robot = get_robot(args.robot)
        else:
            raise ValueError("--robot-states needs --robot or --scene (whose robot the states are)")
        states = read_robot_states(args.robot_states, robot)
        mount = camera_mount(robot, args.camera, T_world_base, scene_name, states.arm)
    result = calibrate_camera(images, board, args.distortion_terms, states, mount)
    fit = result.write(args.out)
    fx, fy, cx, cy = result.intrinsics.values
    size = result.intrinsics.size
    print(f"{args.out}: {size.width}x{size.height}, fx {fx:.2f} fy {fy:.2f} cx {cx:.2f} cy {cy:.2f} px, "
          f"reprojection RMS {result.intrinsics.rms_px:.3f} px over {len(result.used)} of {len(images)} pictures")
    if result.distortion is not None:
        print(f"  distortion (k1 k2 p1 p2 k3...): {' '.join(f'{v:.5f}' for v in result.distortion)}")
    for s in result.skipped:
        print(f"  not used: {s.path.name}: {s.reason}")
    if result.hand_eye is not None and result.pose is not None:
        he = result.hand_eye
        pos = result.pose[:3, 3]
        worst = max(range(len(he.errors_px)), key=lambda i: he.errors_px[i])
        print(f"  {he.mode}: camera at ({pos[0]:.4f}, {pos[1]:.4f}, {pos[2]:.4f}) m in {result.frame}; hand-eye "
              f"RMS {rms(he.errors_px):.3f} px (worst {result.used[worst].path.name}: {he.errors_px[worst]:.3f} px)")
        if he.mode == "eye-to-hand":
            x, y, z = (round(float(v) * 1000, 1) + 0.0 for v in he.Y[:3, 3])  # + 0.0: no "-0.0"
            print(f"  the board's origin in the tool frame: ({x:.1f}, {y:.1f}, {z:.1f}) mm")
        else:
            board_pos = he.Y[:3, 3]
            print(f"  the board's origin in the robot's base frame: ({board_pos[0]:.4f}, {board_pos[1]:.4f}, "
                  f"{board_pos[2]:.4f}) m")
    print(f"  every picture's error: {fit}")
    return 0

