"""Controller calibration of a 7-joint arm against a known "real" cell: time, recovery errors and the held-out RMSE
factor over the nominal (uncalibrated) twin.

    .venv/bin/python bench/calibrate_controller.py --out bench/results_calibrate_controller.json
    .venv/bin/python bench/calibrate_controller.py --seconds 20 --seed 3       # a quicker look

The real cell is the Panda alone on a table with its drive drawn by dostwins.calib.perturb (gains x0.6-1.4,
damping and armature x0.6-1.4, friction loss 0.5-2% of each actuator's force limit, delay 20-60 ms on the 2 ms
physics grid); it plays `dostwins excite`'s trajectory (multisines, seeded) at 500 Hz and logs commanded and
measured joints with Gaussian encoder noise (--noise, rad) and exact velocities. Calibration runs as `dostwins
calibrate controller LOG --robot panda` does (all fields, 25% of the segments held out). The peer is the nominal
twin: the held-out joint RMSE of the twin before calibration over after. The goal is under 5 minutes on this
machine's 2 cores (replay threads: one per core). Time covers calibration only (reading the log, fitting,
evaluating, writing), not the recording.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before MuJoCo loads)
import mujoco  # noqa: E402

from dostwins.calib.cell import cell_scene  # noqa: E402
from dostwins.calib.controller import ControllerCalibConfig, calibrate_controller  # noqa: E402
from dostwins.calib.excite import ExciteConfig, excitation  # noqa: E402
from dostwins.calib.logs import write_csv  # noqa: E402
from dostwins.calib.perturb import perturbed_calibration  # noqa: E402
from dostwins.calib.playback import record_log  # noqa: E402
from dostwins.robots.calibration import Calibration  # noqa: E402

GOAL_S = 300.0


def truth_of(name: str, truth: Calibration, base: Calibration) -> float:
    joint, _, field = name.partition(".")
    if name == "delay":
        return truth.delay_s
    if joint == "gripper":
        return float(truth.gripper[field])
    if field == "kv":  # kv carries kv + damping (damping held at nominal)
        return truth.joints[joint]["kv"] + truth.joints[joint]["damping"] - base.joints[joint]["damping"]
    return truth.joints[joint][field]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="panda", help="robot (default: panda)")
    ap.add_argument("--seconds", type=float, default=60.0, help="log length, s (default: 60)")
    ap.add_argument("--rate", type=float, default=500.0, help="controller rate of the log, Hz (default: 500)")
    ap.add_argument("--seed", type=int, default=11, help="seed of the perturbed cell (default: 11)")
    ap.add_argument("--noise", type=float, default=2e-5, help="encoder noise, rad (default: 2e-5)")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    args = ap.parse_args()

    nominal = cell_scene(args.robot)
    base = Calibration.read(nominal.model, nominal.robot)
    truth = perturbed_calibration(nominal, args.seed)
    traj = excitation(ExciteConfig(seconds=args.seconds, rate=args.rate, seed=0), nominal)
    t0 = time.perf_counter()
    log = record_log(traj, cell_scene(args.robot, calibration=truth), noise_std=args.noise, seed=args.seed)
    record_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = write_csv(log, Path(tmp) / "cell.csv")
        t0 = time.perf_counter()
        doc = calibrate_controller([path], Path(tmp) / f"{args.robot}.toml", ControllerCalibConfig(robot=args.robot),
                                   progress=True)
        seconds = time.perf_counter() - t0
    params = {}
    for name, p in doc["parameters"].items():
        want = truth_of(name, truth, base)
        err = (p["value"] - want) / want if want else None
        params[name] = {"true": want, "nominal": p["nominal"], "fitted": p["value"], "ci95_half_width":
                        p["ci95_half_width"], "status": p["status"], "rel_error": err}
    excited = {n: v for n, v in params.items() if v["status"] != "not identified"}
    worst = max(excited, key=lambda n: abs(excited[n]["rel_error"] or 0.0))
    a = doc["arm_rmse"]["holdout"]
    result = {
        "bench": "calibrate_controller", "robot": args.robot, "log_seconds": args.seconds, "rate_hz": args.rate,
        "rows": len(log), "noise_rad": args.noise, "cell_seed": args.seed, "joints": log.n_arm,
        "parameters_fitted": len(params), "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                                                    "mujoco": mujoco.__version__, "platform": platform.platform()},
        "record_seconds": round(record_s, 2), "calibration_seconds": round(seconds, 2), "goal_seconds": GOAL_S,
        "within_goal": seconds < GOAL_S, "iterations": doc["iterations"], "replays": doc["replays"],
        "max_abs_rel_error": abs(excited[worst]["rel_error"]), "worst_parameter": worst,
        "all_excited_within_10pct": all(abs(v["rel_error"] or 0.0) <= 0.10 for v in excited.values()),
        "not_identified": doc["not_identified"],
        "peer": "the nominal (uncalibrated) twin",
        "holdout_rmse_nominal_rad": a["before"], "holdout_rmse_calibrated_rad": a["after"],
        "holdout_rmse_factor": a["factor"], "parameters": params,
    }
    print(f"{args.robot}: {len(log)} rows ({args.seconds:g} s at {args.rate:g} Hz), {len(params)} parameters: "
          f"calibrated in {seconds:.0f} s (goal < {GOAL_S:.0f} s: {'met' if seconds < GOAL_S else 'missed'}), "
          f"{doc['iterations']} iterations, {doc['replays']} replays")
    print(f"recovery: worst {worst} {100 * result['max_abs_rel_error']:.2f}% off; every excited parameter within "
          f"10%: {result['all_excited_within_10pct']}; not identified: {doc['not_identified'] or 'none'}")
    print(f"held-out joint RMSE: nominal twin {a['before']:.4g} rad, calibrated {a['after']:.4g} rad: "
          f"{a['factor']:.1f}x (goal >= 10x)")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
