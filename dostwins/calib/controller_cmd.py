"""``dostwins excite`` (the trajectory a lab plays to record joint logs) and ``dostwins calibrate controller``
(the drive identified from those logs). Defaults come from :class:`~dostwins.calib.excite.ExciteConfig` and
:class:`~dostwins.calib.controller.ControllerCalibConfig`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .outputs import check_output

LOG_FORMATS = ("Logs: CSV/NPZ with columns t, q_cmd.<joint>, q_meas.<joint> for every arm joint (optional "
               "q_cmd.gripper/q_meas.gripper as 0 closed..1 open, qd_meas.<joint> velocities), a Dexdata episode "
               "(jsonl/<episode>.jsonl, state = measured joints + gripper, action = commanded joints + gripper, "
               "named by meta.json) or a Dexdata dataset folder (every episode). See dostwins/calib/logs.py.")


def _csv_list(text: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return items


def add_excite(sub: argparse._SubParsersAction) -> None:
    from .excite import ExciteConfig

    c = ExciteConfig()
    q = sub.add_parser("excite", help="write a safe excitation trajectory to play on the robot (controller "
                                      "calibration's input)",
                       description="Write a joint trajectory that excites the robot's drive for `dostwins "
                                   "calibrate controller`: per-joint multisines around home within the joint, "
                                   "velocity and acceleration limits, checked in the twin of the cell (no robot "
                                   "geom within --clearance of the scene, the tool above the table), the "
                                   "grippers opening and closing. OUT.csv holds t,q_cmd.<joint>,...,"
                                   "q_cmd.gripper; OUT.json the same rows as Dexdata `joint` controller "
                                   "actions. Play it on the robot, log t, q_cmd.* and q_meas.* at the "
                                   "controller's rate, and calibrate from that log.",
                       epilog="Dry run: --record LOG plays the trajectory in the twin (with --calibration, or a "
                              "perturbed cell with --perturb SEED) and writes the log a real controller would.")
    q.add_argument("--robot", required=True, help="robot name (see `dostwins robots`)")
    q.add_argument("--scene", help="the cell's scene (a name under assets/scenes/ or a .toml path) to check the "
                                   "trajectory against (default: the robot alone on a table)")
    q.add_argument("--seconds", type=float, default=c.seconds, help=f"length in seconds (default: {c.seconds:g})")
    q.add_argument("--rate", type=float, default=c.rate, help=f"rows per second (default: {c.rate:g})")
    q.add_argument("--seed", type=int, default=c.seed, help=f"seed of the multisine phases (default: {c.seed})")
    q.add_argument("--amplitude", type=float, default=c.amplitude,
                   help=f"largest joint excursion from home, rad (default: {c.amplitude:g}; shrunk where the "
                        f"checks need)")
    q.add_argument("--max-velocity", type=float, default=c.max_velocity,
                   help=f"joint speed limit, rad/s (default: {c.max_velocity:g})")
    q.add_argument("--max-acceleration", type=float, default=c.max_acceleration,
                   help=f"joint acceleration limit, rad/s^2 (default: {c.max_acceleration:g})")
    q.add_argument("--max-frequency", type=float, default=c.max_frequency,
                   help=f"highest multisine frequency, Hz (default: {c.max_frequency:g})")
    q.add_argument("--joints", type=_csv_list, help="comma-separated joints to excite (default: every arm joint)")
    q.add_argument("--clearance", type=float, default=c.clearance,
                   help=f"metres kept between the robot and the scene (a third of it between links) (default: "
                        f"{c.clearance:g})")
    q.add_argument("--tcp-height", type=float, default=c.tcp_height,
                   help=f"metres the tool centre point stays above the table (default: {c.tcp_height:g})")
    q.add_argument("--gripper-period", type=float, default=c.gripper_period_s,
                   help=f"seconds per gripper open-close cycle, 0 to keep it open (default: {c.gripper_period_s:g})")
    q.add_argument("--out", type=Path, required=True, help="trajectory CSV to write (the JSON goes beside it)")
    q.add_argument("--record", type=Path, metavar="LOG",
                   help="also play the trajectory in the twin and write its log (.csv or .npz)")
    q.add_argument("--calibration", type=Path, help="with --record: the twin's drive (default: the scene's)")
    q.add_argument("--perturb", type=int, metavar="SEED",
                   help="with --record: play it on a perturbed 'real cell' drawn with this seed "
                        "(dostwins.calib.perturb); its drawn calibration goes to LOG's stem + .truth.toml")
    q.add_argument("--noise", type=float, default=0.0,
                   help="with --record: measurement noise, rad (default: 0)")
    q.set_defaults(func=_excite)


def _excite(args: argparse.Namespace) -> int:
    from dexvla.data.fsio import write_atomic

    from .cell import cell_scene
    from .excite import ExciteConfig, excitation, write_trajectory

    if args.out.suffix != ".csv":
        raise ValueError(f"--out {args.out}: the trajectory is a .csv (its JSON goes beside it)")
    check_output(args.out, "--out")
    if args.record is not None:
        if args.record.suffix not in (".csv", ".npz"):
            raise ValueError(f"--record {args.record}: a log is a .csv or .npz")
        check_output(args.record, "--record")
    if args.record is None and (args.calibration or args.perturb is not None or args.noise):
        raise ValueError("--calibration, --perturb and --noise go with --record")
    if args.calibration and args.perturb is not None:
        raise ValueError("--calibration and --perturb: give one")
    cfg = ExciteConfig(seconds=args.seconds, rate=args.rate, seed=args.seed, amplitude=args.amplitude,
                       max_velocity=args.max_velocity, max_acceleration=args.max_acceleration,
                       max_frequency=args.max_frequency, gripper_period_s=args.gripper_period,
                       clearance=args.clearance, tcp_height=args.tcp_height, joints=args.joints)
    scene = cell_scene(args.robot, args.scene)
    traj = excitation(cfg, scene)
    csv_path, js = write_trajectory(traj, args.out, scene.robot)
    print(f"{csv_path}: {len(traj.t)} rows at {cfg.rate:g} Hz ({cfg.seconds:g} s), {len(traj.info['excited'])} "
          f"joints excited at {traj.info['amplitude_scale']:.0%} of --amplitude; {js}")
    if args.record is not None:
        from .logs import write_csv, write_npz
        from .perturb import perturbed_calibration
        from .playback import record_log

        if args.perturb is not None:
            cal = perturbed_calibration(scene, args.perturb)
            truth = args.record.with_name(args.record.stem + ".truth.toml")
            write_atomic(truth, f"# the perturbed cell's drive (seed {args.perturb})\n" + cal.to_toml())
            cell = cell_scene(args.robot, args.scene, cal)
            print(f"{truth}: the perturbed cell's calibration (what calibration should find)")
        else:
            cell = cell_scene(args.robot, args.scene, args.calibration)
        log = record_log(traj, cell, noise_std=args.noise, seed=args.seed)
        writer = write_npz if args.record.suffix == ".npz" else write_csv
        writer(log, args.record)
        print(f"{args.record}: the twin's log ({len(log)} rows, t, q_cmd.*, q_meas.*, qd_meas.*)")
    return 0


def add_controller(sub: argparse._SubParsersAction) -> None:
    from .controller_options import FIT_FIELDS, ControllerCalibConfig

    c = ControllerCalibConfig(robot="")
    q = sub.add_parser("controller", help="identify the twin's drive (gains, damping, armature, friction, delay) "
                                          "from joint logs",
                       description="System identification of the twin's drive from a real cell's joint logs: each "
                                   "log is cut into segments, each segment replayed in the twin from its measured "
                                   "initial state under the logged commands, and the drive's parameters (per arm "
                                   "joint kp, kv, damping, armature, friction loss; the gripper's kp, kv; one "
                                   "delay) fitted so the replayed joints match the measured ones (mujoco.sysid, "
                                   "bounded least squares). Writes the calibration file OUT and OUT's stem + "
                                   ".fit.json (values, 95% intervals, what the data did not excite, RMSE before "
                                   "and after on training and held-out segments, time taken).",
                       epilog=f"{LOG_FORMATS} kv and damping act alike (-c*qdot): with both in --fit, kv carries "
                              f"their sum and damping stays nominal. Progress goes to stderr; Ctrl-C stops "
                              f"without writing anything.")
    q.add_argument("logs", nargs="+", metavar="LOG", help="a .csv/.npz log, a Dexdata episode .jsonl or a dataset "
                                                          "folder")
    q.add_argument("--robot", required=True, help="robot name (see `dostwins robots`)")
    q.add_argument("--scene", help="the cell's scene (a name under assets/scenes/ or a .toml path); its "
                                   "calibration file is the nominal starting point (default: the robot alone on a "
                                   "table, the model's own values)")
    q.add_argument("--fit", type=_csv_list, default=c.fit,
                   help=f"comma-separated fields to fit (default: {','.join(c.fit)}; choices: "
                        f"{', '.join(FIT_FIELDS)})")
    q.add_argument("--holdout", type=float, default=c.holdout,
                   help=f"fraction of the segments held out for evaluation (default: {c.holdout:g})")
    q.add_argument("--seed", type=int, default=c.seed, help=f"which segments are held out (default: {c.seed})")
    q.add_argument("--segment", type=float, default=c.segment_s,
                   help=f"seconds per replayed segment (default: {c.segment_s:g})")
    q.add_argument("--joints", type=_csv_list, help="comma-separated joints whose parameters are fitted, "
                                                    "'gripper' for the gripper's (default: every arm joint and "
                                                    "the gripper)")
    q.add_argument("--max-iters", type=int, default=c.max_iters,
                   help=f"solver iterations of the main fit (default: {c.max_iters})")
    q.add_argument("--max-delay", type=float, default=c.max_delay_s,
                   help=f"the longest delay considered, s (default: {c.max_delay_s:g})")
    q.add_argument("--threads", type=int, help="replay threads (default: one per core)")
    q.add_argument("--out", type=Path, required=True,
                   help="calibration file to write (calibration/<cell>/<robot>.toml)")
    q.add_argument("--report", type=Path, metavar="DIR", help="also write DIR/report.html (tracking plots on the "
                                                              "held-out segments)")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    q.set_defaults(func=_controller)


def _controller(args: argparse.Namespace) -> int:
    from .controller import calibrate_controller, fit_json_path, rmse_factor
    from .controller_options import ControllerCalibConfig

    check_output(args.out, "--out")
    if args.report is not None:
        check_output(args.report, "--report", folder=True)
    cfg = ControllerCalibConfig(robot=args.robot, scene=args.scene, fit=tuple(args.fit), holdout=args.holdout,
                                seed=args.seed, segment_s=args.segment, max_iters=args.max_iters,
                                max_delay_s=args.max_delay, joints=args.joints, threads=args.threads)
    doc = calibrate_controller(args.logs, args.out, cfg, report=args.report, progress=not args.quiet)
    print(f"{'parameter':22s} {'nominal':>11s} {'fitted':>11s} {'95% +-':>10s}  status")
    for name, p in doc["parameters"].items():
        w = "-" if p["ci95_half_width"] is None else f"{p['ci95_half_width']:.3g}"
        print(f"{name:22s} {p['nominal']:11.5g} {p['value']:11.5g} {w:>10s}  {p['status']}")
    for field, why in doc["held"].items():
        print(f"{field}: {why}")
    a = doc["arm_rmse"]
    for part in ("train", "holdout"):
        if a[part]["after"] is not None and a[part]["factor"] is not None:
            print(f"{part} joint RMSE: {a[part]['before']:.4g} -> {a[part]['after']:.4g} rad "
                  f"({rmse_factor(a[part]['factor'])})")
    h = a["holdout"]
    if doc["holdout_rmse_factor"] is not None and h["after"] > h["before"]:
        print(f"warning: the calibrated twin tracks the held-out segments worse than the nominal one ({h['before']:.4g}"
              f" -> {h['after']:.4g} rad): the training logs do not move the joints as the held-out ones do, or the "
              f"twin differs from the cell in what calibration does not fit (contacts, objects); see the report "
              f"before a scene names {args.out}", file=sys.stderr)
    print(f"wrote {args.out}, {fit_json_path(args.out)}" + (f", {doc['report']}" if "report" in doc else ""),
          file=sys.stdout)
    return 0
