"""Evaluation at GPU speed (issue #16): episodes/hour of a 0.5B CogACT checkpoint (Qwen2.5-0.5B-class LLM,
SigLIP-base tower, DiT-B, 224 px) on the demo suite on one GPU, three ways, in one run:

- ``cpu``: today's evaluator, the peer: the checkpoint served by a ``dexvla serve`` child on the GPU, ``--workers W``
  twin processes on MuJoCo C, each rendering its views on the CPU;
- ``served``: ``--backend mjwarp --worlds N --cameras-on-device``: the episodes as the worlds of one batch of twins on
  the GPU, every step's requests answered by the server's dynamic batching (images copied to the host and sent);
- ``in_process``: the same with ``--in-process``: one ``act_batch`` per step, the images read on the device.

    python bench/eval_gpu.py [--worlds 64 256] [--workers 15] [--out bench/results_eval_gpu.json]
    python bench/eval_gpu.py --tiny --device cpu --worlds 2 --workers 2 --max-steps 8   # a check of the script

The checkpoint is the real trainer's (``--steps`` steps of a random init on ``--data``, or on ``--demos`` expert demos
collected first at 128x128): every path the figure runs is the one a trained checkpoint runs, and the speed does not
depend on the weights' values (an untrained policy fails, so each episode runs to the task's horizon: the slowest
case). Each way is the ``dostwins eval`` command itself (a process of its own, its start-up included), its
``episodes.jsonl`` watched: the figure is the steady episodes/hour once the first ``k`` episodes (``k`` run at a time:
the workers, or the worlds) have ended, so the batched runs evaluate ``2 x N`` episodes (two batches), the CPU one
``--cpu-episodes``. The ratios are each way's steady episodes/hour over the CPU evaluator's.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from record_watch import run_watched, steady_rate  # noqa: E402

SUITE = "demo"  # pick_cube with the Panda (the README's end-to-end demo), its demonstrations collected the same way


def collect(out: Path, demos: int, workers: int) -> Path:
    """``demos`` expert demonstrations of the suite's task at 128x128 (the dataset the checkpoint trains on)."""
    cmd = [sys.executable, "-m", "dostwins.cli", "collect", "--task", "pick_cube", "--scene", "pick_cube_demo.toml",
           "--controller", "ee_abs", "--episodes", str(demos), "--size", "128", "128", "--workers", str(workers),
           "--no-sim", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def train(data: Path, out: Path, steps: int, tiny: bool, device: str) -> Path:
    """``steps`` steps of the 0.5B CogACT (``tiny``: a tiny one) by the real trainer; its checkpoint folder."""
    from dexvla.exp import CogACTConfig, CogACTExp, VLMConfig

    exp = CogACTExp()
    vlm = (VLMConfig(image_size=32) if tiny else
           VLMConfig(llm="qwen2.5-0.5b", vision="siglip-base", image_size=224))
    exp.model = CogACTConfig(vlm=vlm, dit_size="tiny" if tiny else "B", horizon=16, readout_views=-1)
    exp.data.dataset_path, exp.data.num_workers = str(data), 0
    t = exp.trainer
    t.output_dir, t.max_steps, t.save_every, t.batch_size, t.device = str(out), steps, steps, 8, device
    t.progress, t.tensorboard, t.log_every = False, False, max(1, steps)
    return exp.train()


def evaluate(ckpt: Path, way: str, episodes: int, at_once: int, device: str, sim_device: str | None,
             max_steps: int | None, video: bool) -> dict:
    """One ``dostwins eval`` run of ``ckpt`` the given ``way`` (cpu, served, in_process) with ``at_once`` workers
    or worlds: wall time, episodes/hour over the command and steady, mean steps per episode, success, not run."""
    flags = {"cpu": ["--workers", str(at_once)],
             "served": ["--backend", "mjwarp", "--worlds", str(at_once), "--cameras-on-device"],
             "in_process": ["--backend", "mjwarp", "--worlds", str(at_once), "--cameras-on-device", "--in-process"]}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        cmd = [sys.executable, "-m", "dostwins.cli", "eval", str(ckpt), "--device", device, "--suite", SUITE,
               "--episodes", str(episodes), "--out", str(out), *flags[way],
               *(["--sim-device", sim_device] if sim_device and way != "cpu" else []),
               *(["--max-steps", str(max_steps)] if max_steps else []), *([] if video else ["--no-video"])]
        wall, times, recs = run_watched(cmd, out)
    rs = [r for folder in recs.values() for r in folder]
    t = sorted(x for folder in times.values() for x in folder)
    return {"way": way, "command": cmd[1:], "at_once": at_once, "episodes": len(rs), "wall_s": wall,
            "episodes_per_hour_wall": len(rs) / wall * 3600, "first_record_s": t[0] if t else None,
            "steady_episodes_per_hour": steady_rate(t, at_once),
            "steps_per_episode": sum(r["steps"] for r in rs) / max(1, len(rs)),
            "success": sum(bool(r["success"]) for r in rs) / max(1, len(rs)),
            "not_run": sum(bool(r["infra_error"]) for r in rs)}


def _gpu() -> str | None:
    try:
        import torch
    except ModuleNotFoundError:
        return None
    return torch.cuda.get_device_name() if torch.cuda.is_available() else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, help="a Dexdata dataset of the demo task to train on (default: collect one)")
    p.add_argument("--demos", type=int, default=8, help="demonstrations collected when --data is not given")
    p.add_argument("--steps", type=int, default=10, help="training steps of the checkpoint (a random init's)")
    p.add_argument("--worlds", type=int, nargs="+", default=[64, 256], help="worlds of the batched ways")
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1), help="the CPU evaluator's "
                   "twin processes (default: every core but one)")
    p.add_argument("--cpu-episodes", type=int, default=None, help="episodes of the CPU run (default: 4 x workers)")
    p.add_argument("--device", default="cuda", help="the policy's device (cpu with --tiny: a check of the script)")
    p.add_argument("--sim-device", default=None, help="the batched ways' Warp device (default: cuda when present)")
    p.add_argument("--max-steps", type=int, help="cap every episode (default: the task's horizon)")
    p.add_argument("--video", action="store_true", help="record the episodes' videos (default: off)")
    p.add_argument("--tiny", action="store_true", help="a tiny CogACT (a check of the script on a CPU)")
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("results_eval_gpu.json"))
    a = p.parse_args()
    for name in ("demos", "steps", "workers", "cpu_episodes"):
        if (v := getattr(a, name)) is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if any(w < 1 for w in a.worlds):
        p.error(f"--worlds must all be >= 1, got {a.worlds}")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        data = a.data or collect(Path(tmp) / "demos", a.demos, a.workers)
        ckpt = train(data, Path(tmp) / "run", a.steps, a.tiny, a.device)
        print(f"checkpoint {ckpt.name} ({'tiny' if a.tiny else '0.5B'} CogACT, {a.steps} steps)", flush=True)
        runs = [evaluate(ckpt, "cpu", a.cpu_episodes or 4 * a.workers, a.workers, a.device, None, a.max_steps,
                         a.video)]
        for n in a.worlds:
            for way in ("served", "in_process"):
                runs.append(evaluate(ckpt, way, 2 * n, n, a.device, a.sim_device, a.max_steps, a.video))
    base = runs[0]["steady_episodes_per_hour"]
    for r in runs:
        s = r["steady_episodes_per_hour"]
        r["ratio_vs_cpu"] = s / base if s and base else None
        print(f"{r['way']:>10} x{r['at_once']:<4}: {r['episodes']} episodes ({r['steps_per_episode']:.0f} steps) in "
              f"{r['wall_s']:.1f} s: steady {s or float('nan'):.0f} episodes/hour "
              f"({r['ratio_vs_cpu'] or float('nan'):.2f}x the CPU evaluator), {r['episodes_per_hour_wall']:.0f} over "
              f"the command; first record at {r['first_record_s'] or float('nan'):.1f} s; not run {r['not_run']}",
              flush=True)
    doc = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": platform.platform(),
           "cpus": os.cpu_count(), "gpu": _gpu(), "python": platform.python_version(), "load_before": load_before,
           "load_after": os.getloadavg(), "model": "tiny CogACT" if a.tiny else "CogACT 0.5B (qwen2.5-0.5b, "
           "siglip-base, DiT-B, 224 px, horizon 16)", "train_steps": a.steps, "suite": SUITE,
           "max_steps": a.max_steps, "video": a.video, "runs": runs}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
