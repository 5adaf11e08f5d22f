"""A success table on MetaWorld: the scripted policy's demonstrations -> Dexdata -> a policy trained on them ->
scored on a seeded ``metaworld:`` suite, beside the scripted policy on the same seeds.

    python bench/metaworld_table.py --task button-press-topdown-v3 --demos 30 --steps 1500 --episodes 20 \\
        --out out/metaworld_table --json bench/results_metaworld_table.json

Runs the same commands a user runs (``dostwins collect``, ``examples/own_data_exp.py``, ``dostwins eval``), each a
process of its own, and reports success with its Wilson 95% interval.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EVAL_SEED = 100_000


def run(cmd: list[str]) -> str:
    print("$", " ".join(cmd), flush=True)
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"failed ({res.returncode}): {res.stderr[-2000:]}")
    return res.stdout


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 0.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5 / d
    return max(0.0, c - h), min(1.0, c + h)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="button-press-topdown-v3")
    ap.add_argument("--demos", type=int, default=30)
    ap.add_argument("--steps", type=int, default=1500, help="training steps")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes (seeds 100000...)")
    ap.add_argument("--size", type=int, default=64, help="image side in pixels")
    ap.add_argument("--max-steps", type=int, default=150, help="evaluation steps per episode")
    ap.add_argument("--out", type=Path, default=Path("out/metaworld_table"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    py, task = sys.executable, f"metaworld:{args.task}"
    out = args.out.resolve()
    t0 = time.perf_counter()
    run([py, "-m", "dostwins", "collect", "--task", task, "--episodes", str(args.demos), "--size", str(args.size),
         str(args.size), "--out", str(out / "demos")])
    t_collect = time.perf_counter() - t0
    # the scripted policy on the evaluation seeds: collect keeps its successes and counts the rest
    ref = out / "scripted"
    run([py, "-m", "dostwins", "collect", "--task", task, "--episodes", str(args.episodes), "--seed",
         str(EVAL_SEED), "--size", str(args.size), str(args.size), "--out", str(ref)])
    log = [json.loads(x) for x in (ref / "collect_log.jsonl").read_text().splitlines()]
    scripted = sum(bool(x["success"]) for x in log)
    t1 = time.perf_counter()
    run([py, "examples/own_data_exp.py", "--task", "train", "--set", f"data.dataset_path={out / 'demos'}",
         "--set", f"trainer.output_dir={out / 'run'}", "--set", f"trainer.max_steps={args.steps}",
         "--set", f"trainer.save_every={args.steps}", "--set", f"model.vlm.image_size={args.size}",
         "--set", "trainer.progress=false", "--set", "data.num_workers=1"])
    t_train = time.perf_counter() - t1
    ckpt = sorted((out / "run").glob("checkpoint-*"))[-1]
    t2 = time.perf_counter()
    run([py, "-m", "dostwins", "eval", str(ckpt), "--suite", task, "--episodes", str(args.episodes),
         "--max-steps", str(args.max_steps), "--out", str(out / "eval"), "--no-video"])
    t_eval = time.perf_counter() - t2
    res = json.loads((out / "eval" / "results.json").read_text())["overall"]
    rows = [{"policy": "scripted (MetaWorld's)", "successes": scripted, "episodes": len(log),
             "ci95": wilson(scripted, len(log))},
            {"policy": f"OFT (examples/own_data_exp.py, {args.steps} steps on {args.demos} demos)",
             "successes": res["successes"], "episodes": res["episodes"], "ci95": res["ci95"]}]
    for r in rows:
        lo, hi = r["ci95"]
        print(f"{args.task}: {r['policy']}: {r['successes']}/{r['episodes']} [{lo:.0%}, {hi:.0%}]")
    doc = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.node(), "task": args.task,
           "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows,
           "seconds": {"collect": t_collect, "train": t_train, "eval": t_eval}}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
