"""CPU training throughput of the five example Exps (tiny presets) on data collected in a twin.

    python bench/vla_cpu.py [--data DIR] [--steps 200] [--workers 2]

For each policy: samples/s of the whole training step (data loading in worker processes, forward,
backward, AdamW), and the ratio to what the data loader alone delivers with the same workers (a ratio
well below 1 means the model, not the loader, sets the pace). Collects 30 pick_cube / push_buttons
episodes at 96 px first when --data lacks them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dexvla.exp.base import BaseExp  # noqa: E402

SCRIPTS = {"discrete": ("discrete_pick_cube_exp.py", "pick_cube"), "cogact": ("cogact_pick_cube_exp.py", "pick_cube"),
           "oft": ("oft_pick_cube_exp.py", "pick_cube"), "pi0": ("pi0_pick_cube_exp.py", "pick_cube"),
           "memvla": ("memvla_push_buttons_exp.py", "push_buttons")}


def exp_class(script: str) -> type[BaseExp]:
    spec = importlib.util.spec_from_file_location(Path(script).stem, ROOT / "examples" / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return next(v for v in vars(module).values() if isinstance(v, type) and issubclass(v, BaseExp)
                and v.__module__ == module.__name__)


def dataset(root: Path, task: str) -> Path:
    out = root / f"{task}_abs"
    if not (out / "meta.json").exists():
        from dexvla.data.imagesize import ImageSize
        from dostwins.collect import CollectConfig, collect

        collect(CollectConfig(task=task, controller="ee_abs", episodes=30, image_size=ImageSize(height=96, width=96)),
                out, workers=2)
    return out


def loader_rate(exp: BaseExp, batches: int) -> float:
    """Samples/s of the data loader alone (the same pipeline, processor and workers as training)."""
    from dexvla.exp.base import DatasetInfo
    from dexvla.policies.registry import build_policy
    from dexvla.train import dist
    from dexvla.train.loop import ResumableSampler

    reader = exp.open_dataset()
    tok = exp.build_tokenizer(reader)
    policy = build_policy(exp.model, tok)
    info = DatasetInfo.of(reader, exp.image_keys(reader))
    proc = exp.build_processor(tok, policy, list(info.cameras.values()))
    ds = exp.build_dataset(reader, exp.build_pipeline(exp.norm_stats(reader), info), proc, info)
    sampler = ResumableSampler(exp.build_sampler(reader, dist.setup("cpu")))
    loader = exp.build_loader(ds, sampler, proc)
    it = iter(loader)
    next(it)  # workers up
    t0, n = time.perf_counter(), 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += b["input_ids"].shape[0]
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="", help="folder with pick_cube_abs/, push_buttons_abs/ (default: a temp dir)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    root = Path(args.data or tempfile.mkdtemp(prefix="vla_cpu_"))
    results = []
    for policy, (script, task) in SCRIPTS.items():
        exp = exp_class(script)()
        exp.data.dataset_path = str(dataset(root, task))
        exp.data.num_workers = args.workers
        exp.trainer.output_dir = tempfile.mkdtemp(prefix=f"vla_cpu_{policy}_")
        exp.trainer.max_steps = args.steps
        exp.trainer.log_every = args.steps // 2
        exp.trainer.save_every = args.steps
        exp.trainer.progress = False
        exp.train()
        rows = [json.loads(line) for line in (Path(exp.trainer.output_dir) / "metrics.jsonl").read_text().splitlines()]
        train_sps = rows[-1]["samples_per_s"]  # the second half: workers warm
        load_sps = loader_rate(exp, batches=max(args.steps // 4, 10))
        r = {"policy": policy, "batch": exp.trainer.batch_size, "image": exp.model.vlm.image_size,
             "train_samples_per_s": train_sps, "loader_samples_per_s": load_sps, "ratio": train_sps / load_sps}
        results.append(r)
        print(f"{policy:9s} train {train_sps:7.1f} samples/s   loader alone {load_sps:7.1f} samples/s   "
              f"ratio {r['ratio']:.2f}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
