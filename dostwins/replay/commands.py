"""``dostwins replay EPISODE.jsonl | DATASET_DIR``: a recorded episode (or every episode of a dataset) replayed in
its twin, and how far the twin is from the recording (motion, frames, the task's outcome)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..calib.outputs import check_output
from ..scene.spec import RENDER_MODES
from .options import MODES, ReplayOptions, Thresholds

EXIT_NOT_REPLAYED = 4  # a dataset replay with episodes that could not be replayed (as `dostwins eval`'s 4)
RRD_FILE = "replay.rrd"


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``replay`` to the ``dostwins`` parser's subcommands."""
    from ..cli import PROGRESS_HELP

    d, th = ReplayOptions(), Thresholds()
    q = sub.add_parser(
        "replay", help="replay a recorded episode (or a dataset) in its twin and report the gap",
        description="Replay EPISODE.jsonl (<dataset>/jsonl/<episode>.jsonl; the dataset's meta.json and videos are "
                    "found from it) in its twin: reset with the episode's seed, put at the first recorded state "
                    "(the 'sim' key of twin recordings, else the recorded joint positions), then driven open loop by "
                    "the recorded actions (--mode actions) or put at every recorded state (--mode states), every "
                    "recorded camera rendered. OUT/report.json holds motion consistency (per-joint RMSE and max "
                    "error, tool position and orientation error, gripper error, over time and overall, the first "
                    "step over a threshold), visual consistency (PSNR and SSIM per camera and frame) and interaction "
                    "(object pose error where the recording has them, the task's success in replay vs recorded); "
                    "OUT/report.html plots it; OUT/replay.mp4 shows recorded | twin | difference per camera. A "
                    "recording from a real robot (no 'sim' key) has commanded joint targets as actions, named by "
                    "meta.json's action_names: they drive the twin's joint controller. Given a DATASET_DIR, every "
                    "episode is replayed into OUT/<episode>/ with one summary (OUT/summary.json, OUT/index.html).",
        epilog=f"Exit status: 0 replayed; 2 bad input (the episode and the twin do not fit: the error names the "
               f"field); 3 a bug; {EXIT_NOT_REPLAYED} a dataset with episodes that could not be replayed (listed "
               f"under the table, the others reported); 130 interrupted. {PROGRESS_HELP}")
    q.add_argument("episode", type=Path, metavar="EPISODE.jsonl|DATASET_DIR",
                   help="an episode file (<dataset>/jsonl/<episode>.jsonl) or a dataset folder (every episode)")
    q.add_argument("--out", type=Path, required=True, help="output folder (created)")
    q.add_argument("--mode", choices=MODES, default=d.mode,
                   help=f"actions: open loop from the first state with the recorded actions; states: the twin put at "
                        f"every recorded state (appearance alone) (default: {d.mode})")
    q.add_argument("--scene", help="the twin's scene: a file under assets/scenes/ or a path (default: the one the "
                                   "episode was collected in; a real robot's recording needs its cell's)")
    q.add_argument("--calibration", action="append", default=[], metavar="FILE",
                   help="a controller calibration TOML replacing the scene's; repeat the option for several files "
                        "(camera calibrations are named by the scene: give the calibrated scene with --scene) "
                        "(default: the scene's)")
    q.add_argument("--render-mode", choices=RENDER_MODES,
                   help="render every camera as meshes, gaussian splats or both (default: as recorded, else each "
                        "camera's own mode)")
    q.add_argument("--rrd", nargs="?", const="", type=str, metavar="FILE",
                   help=f"also write a rerun recording: FILE (default OUT/{RRD_FILE}); for a dataset, "
                        f"OUT/<episode>/{RRD_FILE} per episode (default: none)")
    q.add_argument("--no-video", action="store_true", help="do not write OUT/replay.mp4 (default: write it)")
    q.add_argument("--no-render", action="store_true",
                   help="motion only: render and compare no frames (the speed of the physics alone) (default: render)")
    q.add_argument("--workers", type=int, default=1, help="a dataset: parallel worker processes (default: 1)")
    q.add_argument("--joint-threshold", type=float, default=th.joint_rad, metavar="RAD",
                   help=f"an arm joint's error that counts as diverged (default: {th.joint_rad:g} rad)")
    q.add_argument("--ee-pos-threshold", type=float, default=th.ee_pos_mm, metavar="MM",
                   help=f"a tool position error that counts as diverged (default: {th.ee_pos_mm:g} mm)")
    q.add_argument("--ee-rot-threshold", type=float, default=th.ee_rot_deg, metavar="DEG",
                   help=f"a tool orientation error that counts as diverged (default: {th.ee_rot_deg:g} deg)")
    q.add_argument("--gripper-threshold", type=float, default=th.gripper, metavar="X",
                   help=f"a gripper opening error (0 closed .. 1 open) that counts as diverged "
                        f"(default: {th.gripper:g})")
    q.add_argument("--object-threshold", type=float, default=th.object_mm, metavar="MM",
                   help=f"an object position error that counts as diverged (default: {th.object_mm:g} mm)")
    q.add_argument("--worst-frames", type=int, default=d.worst_frames, metavar="K",
                   help=f"frames with the lowest PSNR shown per camera in report.html (default: {d.worst_frames})")
    q.set_defaults(func=_replay)


def _options(args: argparse.Namespace, rrd: Path | None) -> ReplayOptions:
    th = Thresholds(joint_rad=args.joint_threshold, ee_pos_mm=args.ee_pos_threshold, ee_rot_deg=args.ee_rot_threshold,
                    gripper=args.gripper_threshold, object_mm=args.object_threshold)
    return ReplayOptions(mode=args.mode, scene=args.scene, calibration=tuple(args.calibration),
                         render_mode=args.render_mode, render=not args.no_render, video=not args.no_video, rrd=rrd,
                         thresholds=th, worst_frames=args.worst_frames)


def _replay(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    src: Path = args.episode
    check_output(args.out, "--out", folder=True)
    if args.rrd:
        check_output(args.rrd, "--rrd")
    if src.is_dir():
        from .dataset import replay_dataset, summary_table

        if args.rrd:
            raise ValueError("--rrd: a dataset's recordings go to OUT/<episode>/replay.rrd: give --rrd without FILE")
        summary = replay_dataset(src, args.out, _options(args, None), workers=args.workers, rrd=args.rrd is not None,
                                 progress=True)
        print(summary_table(summary))
        print(f"wrote {args.out / 'summary.json'} and {args.out / 'index.html'}")
        return EXIT_NOT_REPLAYED if summary["failed"] else 0
    from .report import summary_text
    from .write import replay_episode

    rrd = None if args.rrd is None else (Path(args.rrd) if args.rrd else args.out / RRD_FILE)
    rep = replay_episode(src, args.out, _options(args, rrd), progress=True)
    print(summary_text(rep))
    sys.stdout.flush()
    return 0
