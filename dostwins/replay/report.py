"""A replay's report: ``report.json`` (everything measured), the one-screen terminal summary.

``report.json``::

    {"episode", "jsonl", "dataset", "mode", "steps", "fps", "twin": {robot, task, scene, controller, seed,
     calibration, render_mode, cameras}, "thresholds", "notes": [...],
     "sim": {compared, exact, bit_exact, first_mismatch, max_qpos_diff, targets_exact} | null,
     "motion": {"joints": {names, rmse, max, per_joint: [{name, rmse, mean, max, max_step}], first_exceed} | null,
                "ee": [{arm, pos_mm: {rmse, mean, max, max_step}, rot_deg: {...}}], "gripper": [{arm, rmse, ...}],
                "first_exceed": {step, what, value, threshold} | null},
     "objects": {name: {pos_mm, rot_deg}} | null, "success": {recorded, replay, replay_step},
     "visual": {"cameras": {name: {psnr: {mean, min, max, min_step}, ssim: {mean, min, max, min_step},
                format_floor_psnr, worst_frames: [steps]}}, "psnr_mean", "ssim_mean"} | null,
     "timing": {wall_s, step_s, render_s, compare_s, sinks_s, episode_s, realtime_factor, step_realtime_factor},
     "series": {joint_names, joints_recorded, joints_twin, joint_error, ee_pos_mm, ee_rot_deg, gripper_error,
                objects_pos_mm, psnr, ssim}, "outputs": {report_json, report_html, video, rrd}}

Errors are twin minus recording (joints, in the twin's joint order, radians) or their magnitudes (tool position
in mm, orientation in degrees, both in the robot's base frame; gripper opening 0..1; object position in mm,
world frame). Step ``t`` compares recorded line ``t`` with the twin after ``t`` actions (actions mode) or put at
that line's state (states mode). ``format_floor_psnr`` is the PSNR of the twin's own frames after the recorded
video's pixel-format conversion alone (4:2:0 chroma for yuv420p): the most a perfect twin reaches against the
recording (the codec loses a little more).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dexvla.data.fsio import write_json_atomic

from . import metrics
from .run import Replayed, realtime_factor
from .options import ReplayOptions
from .setup import arm_joint_names

REPORT_JSON = "report.json"


def _stats(x: np.ndarray) -> dict[str, Any]:
    return metrics.summary(x)


def _frame_stats(values: list[float]) -> dict[str, Any]:
    a = np.asarray(values, dtype=np.float64)
    if not len(a):
        return {"mean": None, "min": None, "max": None, "min_step": None}
    return {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max()), "min_step": int(np.argmin(a))}


def errors(r: Replayed) -> dict[str, np.ndarray]:
    """Per-step errors: ``joints`` [N, J] (signed, rad), ``ee_pos_mm`` / ``ee_rot_deg`` / ``gripper`` [N, A],
    ``obj_pos_mm:<name>`` / ``obj_rot_deg:<name>`` [N]."""
    a, b = r.recorded, r.replayed
    out: dict[str, np.ndarray] = {}
    if a.joints is not None and b.joints is not None:
        out["joints"] = b.joints - a.joints
    out["ee_pos_mm"] = np.linalg.norm(b.ee_pos - a.ee_pos, axis=-1) * 1000.0
    out["ee_rot_deg"] = np.degrees(metrics.rotation_angle(a.ee_quat, b.ee_quat))
    out["gripper"] = np.abs(b.gripper - a.gripper)
    for name, rec in a.objects.items():
        twin = b.objects[name]
        out[f"obj_pos_mm:{name}"] = np.linalg.norm(twin[:, :3] - rec[:, :3], axis=-1) * 1000.0
        out[f"obj_rot_deg:{name}"] = np.degrees(metrics.rotation_angle(rec[:, 3:], twin[:, 3:]))
    return out


def build_report(r: Replayed, opts: ReplayOptions, outputs: dict[str, str | None]) -> dict[str, Any]:
    rec, twin, th = r.rec, r.twin, opts.thresholds
    env = twin.env
    arms = twin.arms
    err = errors(r)
    names = arm_joint_names(env)
    exceed: dict[str, tuple[np.ndarray, float]] = {}
    motion: dict[str, Any] = {"joints": None}
    if "joints" in err:
        j = err["joints"]
        per = [{"name": nm, **_stats(j[:, k])} for k, nm in enumerate(names)]
        exceed["joint"] = (j, th.joint_rad)
        motion["joints"] = {"rmse": float(np.sqrt(np.mean(j ** 2))), "max": float(np.abs(j).max(initial=0.0)),
                            "per_joint": per, "first_exceed": metrics.first_exceed({"joint": (j, th.joint_rad)})}
    motion["ee"] = [{"arm": arm, "pos_mm": _stats(err["ee_pos_mm"][:, i]), "rot_deg": _stats(err["ee_rot_deg"][:, i])}
                    for i, arm in enumerate(arms)]
    motion["gripper"] = [{"arm": arm, **_stats(err["gripper"][:, i])} for i, arm in enumerate(arms)]
    exceed["tool position (mm)"] = (err["ee_pos_mm"], th.ee_pos_mm)
    exceed["tool orientation (deg)"] = (err["ee_rot_deg"], th.ee_rot_deg)
    exceed["gripper"] = (err["gripper"], th.gripper)
    objects = None
    if r.recorded.objects:
        objects = {}
        for name in r.recorded.objects:
            pos, rot = err[f"obj_pos_mm:{name}"], err[f"obj_rot_deg:{name}"]
            objects[name] = {"pos_mm": _stats(pos), "rot_deg": _stats(rot),
                             "first_exceed": metrics.first_exceed({name: (pos, th.object_mm)})}
            exceed[f"object {name} (mm)"] = (pos, th.object_mm)
    motion["first_exceed"] = metrics.first_exceed(exceed)
    if motion["joints"] is not None and motion["first_exceed"] and motion["first_exceed"]["what"] == "joint":
        k = int(np.argmax(np.abs(err["joints"][motion["first_exceed"]["step"]])))
        motion["first_exceed"]["what"] = f"joint {names[k]} (rad)"
    visual = None
    if r.frames is not None:
        cams = {}
        for cam in r.frames.psnr:
            cams[cam] = {"psnr": _frame_stats(r.frames.psnr[cam]), "ssim": _frame_stats(r.frames.ssim[cam]),
                         "format_floor_psnr": _frame_stats(r.frames.floor[cam])["mean"],
                         "worst_frames": [w[1] for w in r.frames.ranked(cam)]}
        visual = {"cameras": cams,
                  "psnr_mean": float(np.mean([c["psnr"]["mean"] for c in cams.values()])) if cams else None,
                  "ssim_mean": float(np.mean([c["ssim"]["mean"] for c in cams.values()])) if cams else None}
    n, fps = rec.steps, float(rec.meta.fps)
    tm = dict(r.timing)
    tm.update(episode_s=n / fps, realtime_factor=realtime_factor(n, fps, tm["wall_s"]),
              step_realtime_factor=realtime_factor(n, fps, tm["step_s"]) if opts.mode == "actions" else None)
    series: dict[str, Any] = {"joint_names": names if "joints" in err else None,
                              "joints_recorded": _rows(r.recorded.joints), "joints_twin": _rows(r.replayed.joints),
                              "joint_error": _rows(err.get("joints")), "ee_pos_mm": _rows(err["ee_pos_mm"]),
                              "ee_rot_deg": _rows(err["ee_rot_deg"]), "gripper_recorded": _rows(r.recorded.gripper),
                              "gripper_twin": _rows(r.replayed.gripper), "gripper_error": _rows(err["gripper"]),
                              "objects_pos_mm": {o: _rows(err[f"obj_pos_mm:{o}"]) for o in r.recorded.objects},
                              "psnr": dict(r.frames.psnr) if r.frames else {},
                              "ssim": dict(r.frames.ssim) if r.frames else {}}
    return {"episode": rec.name, "jsonl": str(rec.jsonl), "dataset": str(rec.root), "mode": opts.mode, "steps": n,
            "fps": fps,
            "twin": {"robot": env.robot.name, "task": twin.task, "scene": str(twin.scene_file),
                     "controller": twin.controller, "seed": twin.seed, "calibration": twin.calibration,
                     "render_mode": opts.render_mode or rec.collect.get("render_mode"),
                     "cameras": {v: size.to_wh() for v, (_c, size) in env.views.items()}},
            "thresholds": {"joint_rad": th.joint_rad, "ee_pos_mm": th.ee_pos_mm, "ee_rot_deg": th.ee_rot_deg,
                           "gripper": th.gripper, "object_mm": th.object_mm},
            "notes": list(twin.notes), "sim": r.sim, "motion": motion, "objects": objects, "success": r.success,
            "visual": visual, "timing": tm, "series": series, "outputs": outputs}


def _rows(a: np.ndarray | None) -> list | None:
    return None if a is None else np.asarray(a, dtype=np.float64).tolist()


def write_json(out: Path, report: dict[str, Any]) -> Path:
    path = Path(out) / REPORT_JSON
    write_json_atomic(path, _finite(report))
    return path


def _finite(x: Any) -> Any:
    """``x`` with non-finite floats as None (JSON has no inf or NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def read_json(path: Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


# ---------------------------------------------------------------------------------------------- terminal
def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _exceed_line(fe: dict[str, Any] | None, th: dict[str, float]) -> str:
    limits = (f"joints {th['joint_rad']:g} rad, tool {th['ee_pos_mm']:g} mm / {th['ee_rot_deg']:g} deg, gripper "
              f"{th['gripper']:g}, objects {th['object_mm']:g} mm")
    if fe is None:
        return f"  first step over a threshold: none ({limits})"
    return (f"  first step over a threshold: {fe['step']} ({fe['what']} {fe['value']:.4g} > {fe['threshold']:g}; "
            f"thresholds: {limits})")


def _row(label: str, v: dict[str, Any], tail: str = "") -> str:
    at = f"{v['max_step']}{tail}" if v["max"] else "-"
    return f"  {label:<22}{v['rmse']:>12.4g}{v['max']:>12.4g}  {at}"


def summary_text(rep: dict[str, Any]) -> str:
    """The one-screen terminal summary of a report."""
    tw, m = rep["twin"], rep["motion"]
    out = [f"replay {rep['episode']} ({rep['jsonl']}): {rep['steps']} steps at {rep['fps']:g} Hz, {rep['mode']} "
           f"mode; {tw['robot']} in {Path(tw['scene']).stem} ({tw['controller']} controller"
           + (f", calibration {Path(tw['calibration']).name}" if tw["calibration"] else "") + ")"]
    out += [f"  note: {n}" for n in rep["notes"]]
    s = rep["sim"]
    if s is not None:
        state = "bit-exact" if s["bit_exact"] else \
            f"differs from step {s['first_mismatch']} (qpos by up to {s['max_qpos_diff']:.3g})"
        tgt = "" if s["targets_exact"] is None else ("; joint targets exact" if s["targets_exact"] else
                                                       "; joint targets differ")
        out.append(f"  sim state: {state}, {s['exact']}/{s['compared']} steps equal to the recording{tgt}")
    out.append(f"  {'motion':<22}{'rmse':>12}{'max':>12}  at step")
    if m["joints"] is not None:
        worst = max(m["joints"]["per_joint"], key=lambda j: j["rmse"])
        out.append(_row("joints (rad)", {**m["joints"], "max_step": worst["max_step"]},
                        f" (worst {worst['name']})" if worst["max"] else ""))
    for e in m["ee"]:
        arm = "" if e["arm"] == "arm" else f" {e['arm']}"
        out.append(_row("tool pos (mm)" + arm, e["pos_mm"]))
        out.append(_row("tool rot (deg)" + arm, e["rot_deg"]))
    for g in m["gripper"]:
        out.append(_row("gripper" + ("" if g["arm"] == "arm" else f" {g['arm']}"), g))
    for name, o in (rep["objects"] or {}).items():
        out.append(_row(f"{name} pos (mm)", o["pos_mm"]))
    out.append(_exceed_line(m["first_exceed"], rep["thresholds"]))
    sc = rep["success"]
    yn = {True: "yes", False: "no", None: "unknown"}
    if sc["replay"] is None:
        out.append(f"  success: recorded {yn[sc['recorded']]}, replay not judged (no twin task)")
    else:
        at = f" (after {sc['replay_step']} actions)" if sc["replay"] else ""
        out.append(f"  success: recorded {yn[sc['recorded']]}, replay {yn[sc['replay']]}{at}")
    v = rep["visual"]
    if v is not None:
        out.append(f"  {'camera':<22}{'PSNR mean':>11}{'min':>8}{'SSIM mean':>11}{'min':>8}{'floor':>9}  worst steps")
        for cam, c in v["cameras"].items():
            out.append(f"  {cam:<22}{_f(c['psnr']['mean'], '.2f'):>11}{_f(c['psnr']['min'], '.2f'):>8}"
                       f"{_f(c['ssim']['mean'], '.4f'):>11}{_f(c['ssim']['min'], '.4f'):>8}"
                       f"{_f(c['format_floor_psnr'], '.2f'):>9}  {', '.join(map(str, c['worst_frames'])) or '-'}")
    t = rep["timing"]
    step = "" if t["step_realtime_factor"] is None else f"; stepping alone {t['step_realtime_factor']:.2f}x"
    out.append(f"  time: {t['wall_s']:.2f} s for {t['episode_s']:.2f} s of recording ({t['realtime_factor']:.2f}x real "
               f"time{step})")
    wrote = [p for p in rep["outputs"].values() if p]
    if wrote:
        out.append(f"  wrote {', '.join(wrote)}")
    return "\n".join(out)
