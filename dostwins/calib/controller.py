"""``dostwins calibrate controller``: the twin's drive identified from a real cell's joint logs.

Every log (:mod:`dostwins.calib.logs`: CSV/NPZ, a Dexdata episode or dataset) is cut into segments of
``segment_s``; a seeded ``holdout`` fraction of the segments is kept aside. Each segment is replayed in the twin
from its measured initial state under the logged commands (:mod:`dostwins.calib.rollouts`) and the drive's
parameters are fitted on the training segments (:mod:`dostwins.calib.sysid_fit`). Outputs:

- ``OUT`` (``calibration/<cell>/<robot>.toml``): the calibration file (:class:`~dostwins.robots.calibration.
  Calibration`): every arm joint's kp, kv, damping, armature, friction loss (fitted values where fitted,
  nominal elsewhere), the gripper table and ``delay_s``; a scene names it in ``[robot] calibration``.
- ``<robot>.fit.json`` beside it: each fitted parameter's nominal and fitted value, 95% interval and status
  (``identified``: interval within 10% of the value; ``weak``; ``not identified``: the data did not excite it,
  left at nominal), the fields held and why (kv/damping), per joint RMSE of the replayed joints before
  (nominal twin) and after, on training and held-out segments, the held-out RMSE factor, and the time taken.
- with ``report``: ``DIR/report.html`` (:mod:`dostwins.calib.fit_report`).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from dexvla.data.fsio import write_atomic

from ..robots.calibration import Calibration
from .cell import cell_scene
from .logs import LogError, joint_columns, name_table, read_logs
from .rollouts import TwinReplay
from .controller_options import ControllerCalibConfig
from .sysid_fit import DriveFit, FitOutcome, calibration_of, drive_parameters, identify


def fit_json_path(out: str | Path) -> Path:
    """``<robot>.fit.json`` beside the calibration file ``<robot>.toml``."""
    out = Path(out)
    return out.with_name(out.stem + ".fit.json")


def split_segments(n: int, holdout: float, seed: int) -> tuple[list[int], list[int]]:
    """(training, held-out) segment indices: a seeded ``holdout`` fraction held out (at least one of each)."""
    if holdout == 0:
        return list(range(n)), []
    if n < 2:
        raise LogError(f"the logs make {n} segment; a holdout needs at least 2 (longer logs, more logs, a "
                       f"shorter --segment, or --holdout 0)")
    k = min(n - 1, max(1, int(round(holdout * n))))
    hold = sorted(int(i) for i in np.random.default_rng(seed).choice(n, k, replace=False))
    return [i for i in range(n) if i not in hold], hold


def _rmse(fit: DriveFit, preds: list[np.ndarray], segs: list[int]) -> np.ndarray:
    if not segs:
        return np.full(len(fit.replay.columns), math.nan)
    err = np.concatenate([p - fit.replay.measured(s) for p, s in zip(preds, segs, strict=True)])
    return np.sqrt((err ** 2).mean(axis=0))


def _param_doc(outcome: FitOutcome, h: float) -> dict[str, Any]:
    out = {}
    for s in outcome.specs:
        v, w = outcome.values[s.name], outcome.half_widths.get(s.name, math.inf)
        nom = s.nominal
        if s.name == "delay":  # steps -> seconds
            v, w, nom = v * h, w * h, round(nom) * h
        entry = {"nominal": nom, "value": v, "ci95_half_width": w if math.isfinite(w) else None,
                 "ci95": [v - w, v + w] if math.isfinite(w) else None,
                 "status": outcome.status.get(s.name, "identified")}
        if s.name in outcome.notes:
            entry["note"] = outcome.notes[s.name]
        if s.name == "delay":
            entry["unit"] = "s"
            entry["resolution_s"] = h
        out[s.name] = entry
    return out


def calibrate_controller(logs: list[str | Path], out: str | Path, cfg: ControllerCalibConfig,
                         report: str | Path | None = None, progress: bool = True,
                         stream: IO[str] | None = None) -> dict[str, Any]:
    """Fit the drive of ``cfg.robot`` to ``logs``; write ``out`` (TOML) and its fit.json (and the report).
    Returns the fit.json document."""
    t0 = time.perf_counter()
    stream = stream if stream is not None else sys.stderr
    out = Path(out)
    if out.suffix != ".toml":
        raise ValueError(f"--out {out}: a calibration file is a .toml (e.g. calibration/<cell>/{cfg.robot}.toml)")
    scene = cell_scene(cfg.robot, cfg.scene)
    robot = scene.robot
    joints_all, _ = joint_columns(robot)
    if cfg.joints is None:
        joints, gripper = joints_all, True
    else:
        table = name_table(robot)
        arm = [j for j in cfg.joints if j != "gripper"]
        bad = [j for j in arm if j not in table or table[j] not in joints_all]
        if bad:
            raise ValueError(f"--joints: no arm joint {bad[0]!r} on {robot.name} (joints: {', '.join(joints_all)}, "
                             f"and gripper)")
        joints, gripper = [table[j] for j in arm], "gripper" in cfg.joints
    recs = read_logs(list(logs), robot, scene.binding)
    replay = TwinReplay(scene, recs, cfg.segment_s, cfg.max_delay_s, cfg.threads)
    train, hold = split_segments(len(replay.segments), cfg.holdout, cfg.seed)
    nominal = Calibration.read(scene.model, robot)
    nominal.delay_s = scene.calibration.delay_s
    nominal.source = scene.calibration.source
    specs, held = drive_parameters(replay, nominal, tuple(cfg.fit), joints, cfg.max_delay_s, gripper)
    if not specs:
        raise ValueError(f"--fit {','.join(cfg.fit)}: nothing to fit")
    if progress:
        print(f"calibrate controller: {len(recs)} log(s), {sum(len(r) for r in recs)} rows, "
              f"{len(replay.segments)} segments ({len(train)} training, {len(hold)} held out)", file=stream,
              flush=True)
    outcome = identify(replay, nominal, specs, held, train, cfg.max_iters, stream, progress)
    fitted = calibration_of(nominal, specs, outcome.values, replay.h)
    # evaluation: nominal and fitted twin on every segment
    ev = DriveFit(replay, nominal, specs, train, stream, progress=False)
    every = list(range(len(replay.segments)))
    before, after = ev.predict([{s.name: s.nominal for s in specs}, outcome.values], every)
    cols = replay.columns
    rmse: dict[str, Any] = {}
    arm_rmse: dict[str, Any] = {}
    for part, segs in (("train", train), ("holdout", hold)):
        b = _rmse(ev, [before[i] for i in segs], segs)
        a = _rmse(ev, [after[i] for i in segs], segs)
        rmse[part] = {"before": dict(zip(cols, b.tolist(), strict=True)),
                      "after": dict(zip(cols, a.tolist(), strict=True))}
        ab, aa = float(np.sqrt(np.mean(b[:replay.n_arm] ** 2))), float(np.sqrt(np.mean(a[:replay.n_arm] ** 2)))
        arm_rmse[part] = {"before": ab, "after": aa, "factor": ab / aa if aa > 0 else math.inf}
    seconds = time.perf_counter() - t0
    doc = {
        "robot": robot.name, "scene": scene.spec.name, "nominal": nominal.source, "calibration": str(out),
        "logs": [{"source": r.source, "rows": len(r), "seconds": r.duration, "rate_hz": 1.0 / r.dt,
                  "gripper": r.has_gripper, "velocities": r.qd_meas is not None} for r in recs],
        "config": {**asdict(cfg), "fit": list(cfg.fit)},
        "physics_timestep": replay.h,
        "segments": {"train": train, "holdout": hold, "count": len(replay.segments)},
        "parameters": _param_doc(outcome, replay.h),
        "held": held,
        "not_identified": [n for n, s in outcome.status.items() if s == "not identified"],
        "rmse_unit": "rad (gripper: opening 0..1)",
        "rmse": rmse, "arm_rmse": arm_rmse,
        "holdout_rmse_factor": arm_rmse["holdout"]["factor"] if hold else None,
        "iterations": outcome.iterations, "replays": outcome.evaluations, "cost": outcome.cost,
        "seconds": seconds,
    }
    doc = _finite(doc)
    fitted.source = str(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    header = (f"# {robot.name} drive identified by `dostwins calibrate controller` from {len(recs)} log(s); "
              f"see {fit_json_path(out).name}\n")
    write_atomic(out, header + fitted.to_toml())
    write_atomic(fit_json_path(out), json.dumps(doc, indent=1, allow_nan=False) + "\n")
    if report is not None:
        from .fit_report import write_report

        doc["report"] = str(write_report(Path(report), doc, replay, hold or train, before, after))
    if progress:
        f = doc["holdout_rmse_factor"]
        print(f"calibrate controller: wrote {out} and {fit_json_path(out).name}"
              + (f"; held-out joint RMSE {arm_rmse['holdout']['before']:.3g} -> {arm_rmse['holdout']['after']:.3g} "
                 f"rad ({rmse_factor(f)})" if hold else "") + f"; {seconds:.0f} s", file=stream, flush=True)
    return doc


def rmse_factor(factor: float | None) -> str:
    """An RMSE factor (before over after) as the terminal says it: ``384.0x``, or ``3.2x worse`` below 1."""
    if factor is None:
        return "exact"
    return f"{factor:.1f}x" if factor >= 1 else f"{1 / factor:.3g}x worse" if factor > 0 else "worse"


def _finite(o: Any) -> Any:
    """JSON-ready: numpy scalars as Python numbers, NaN and infinities as None (no held-out segments, an
    exact fit's factor)."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
