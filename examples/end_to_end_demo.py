"""The whole loop on a laptop CPU: demonstrations from a twin, a small VLA trained on them, the checkpoint
submitted to the twin evaluator, and its success rate against the mean-action baseline.

    python examples/end_to_end_demo.py [--out out/demo] [--episodes 60] [--steps 2000] [--eval-episodes 20]

Each stage is the command a user would type (printed as it runs), so the demo doubles as a walkthrough:

1. ``dostwins collect``: the scripted expert picks up the cube (narrow-layout variant of ``pick_cube``),
   recorded as a Dexdata dataset with absolute end-effector actions and 96x96 views;
2. ``python examples/oft_pick_cube_exp.py --task train``: OpenVLA-OFT with a tiny Qwen2 + SigLIP from
   scratch (parallel decoding of 8-step chunks relative to the state, a spatial readout of the wrist view);
3. ``dostwins eval CHECKPOINT --suite demo``: 20 seeded episodes no demonstration used, served through
   the inference service; then the same for ``--mean-action`` (the policy's mean action at every step);
4. ``dostwins eval compare``: the two side by side, with the verdict the episodes support (the 95% interval
   of the difference, :func:`dostwins.eval.results.verdict`); the demo prints and records that same verdict
   (``OUT/summary.json``: ``verdict``, and ``beats_baseline`` only when the policy is better by it).
   ``OUT/eval/policy/report.html`` has plots and videos.

Re-running resumes every stage (collected episodes, the trained checkpoint, finished eval episodes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
# the policy reads the wrist view alone: the cube's offset from the gripper is what it shows best (18/20 against
# 14/20 with both views, bench/RESULTS.md "The end-to-end demo"); --set overrides come after and win
WRIST_ONLY = ['data.image_keys=["wrist"]']  # the Exp's readout reads as many views as the data gives (-1)
NAMES = ("mean_action", "policy")  # the two evaluations' folders under OUT/eval, as `eval compare` names them


def stage(title: str, cmd: list[str]) -> float:
    print(f"\n== {title}\n$ {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    took = time.perf_counter() - t0
    print(f"   ({took:.0f} s)", flush=True)
    return took


def conclusion(policy: dict[str, Any], baseline: dict[str, Any]) -> dict[str, Any]:
    """What the demo concludes from the two ``overall`` summaries: the verdict ``dostwins eval compare`` prints
    for them, and whether it says the policy beats the baseline."""
    from dostwins.eval.results import verdict

    said = verdict(baseline, policy, NAMES)
    return {"verdict": said, "beats_baseline": said == f"{NAMES[1]} is better"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="where everything goes (default: out/demo)")
    p.add_argument("--episodes", type=int, default=60, help="demonstrations to collect (default: 60)")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default: 2000)")
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes (default: 20)")
    p.add_argument("--workers", type=int, default=2, help="processes for collection and evaluation (default: 2)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="a training override passed on to the Exp (repeatable), e.g. --set augment.brightness=0")
    p.add_argument("--scheme", default="sync", help="how the policy's chunks become actions (dostwins eval --scheme; "
                                                   "default: sync)")
    p.add_argument("--replan", type=int, default=None, help="sync: actions executed per chunk (default: the whole "
                                                            "chunk)")
    args = p.parse_args(argv)
    out = args.out.resolve()
    py, dostwins = sys.executable, [sys.executable, "-m", "dostwins"]
    times = {}
    data, run = out / "data", out / "run"
    times["collect"] = stage("collect demonstrations in the twin", [
        *dostwins, "collect", "--task", "pick_cube", "--scene", "pick_cube_demo.toml", "--controller", "ee_abs",
        "--episodes", str(args.episodes), "--size", "96", "96", "--workers", str(args.workers), "--no-sim",
        "--out", str(data)])
    checkpoint = run / f"checkpoint-{args.steps:08d}"
    train = [py, str(HERE / "oft_pick_cube_exp.py"), "--task", "train", "--set", f"data.dataset_path={data}",
             "--set", f"trainer.output_dir={run}", "--set", f"trainer.max_steps={args.steps}",
             "--set", f"trainer.save_every={args.steps}", *(a for kv in WRIST_ONLY + args.sets for a in ("--set", kv))]
    if checkpoint.exists():
        print(f"\n== train: {checkpoint} exists, skipping")
    else:
        times["train"] = stage("train OpenVLA-OFT (tiny) on the CPU", train + (["--resume"] if run.exists() else []))
    evals = {}
    scheme = ["--scheme", args.scheme, *(["--replan", str(args.replan)] if args.replan else [])]
    for name, extra in ((NAMES[1], scheme), (NAMES[0], ["--mean-action"])):
        dest = out / "eval" / name
        times[f"eval {name}"] = stage(f"evaluate: {name.replace('_', ' ')}", [
            *dostwins, "eval", str(checkpoint), "--suite", "demo", "--episodes", str(args.eval_episodes),
            "--workers", str(args.workers), "--device", "cpu", "--out", str(dest), *extra])
        evals[name] = json.loads((dest / "results.json").read_text())["overall"]
    stage("compare", [*dostwins, "eval", "compare", *(str(out / "eval" / n) for n in NAMES)])
    pol, base = evals[NAMES[1]], evals[NAMES[0]]
    said = conclusion(pol, base)
    print(f"\ntrained policy: {pol['success_rate']:.0%} success ({pol['successes']}/{pol['episodes']}); "
          f"mean-action baseline: {base['success_rate']:.0%} ({base['successes']}/{base['episodes']}); "
          f"{said['verdict']} (the 95% interval of the difference, as `eval compare` says)")
    print("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    print(f"report: {out / 'eval' / 'policy' / 'report.html'}")
    summary = {"policy": pol, "mean_action": base, "seconds": times, **said}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
