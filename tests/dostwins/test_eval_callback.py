"""Twin evaluation as a training callback: a tiny OFT trained 2 steps has its checkpoint scored in the twin,
the success rate logged with the training metrics."""

from __future__ import annotations

import json

import torch

from dostwins.eval.callback import TwinEvalCallback
from dostwins.eval.results import read_records

from ..examples.test_vla_examples import TINY, args, exp_class


def test_checkpoints_are_scored_during_training(twin_dataset, tmp_path):
    base = exp_class("oft")

    class Scored(base):
        def callbacks(self):
            return [TwinEvalCallback("demo", episodes=2, max_steps=6, every=1)]

    torch.set_num_threads(1)
    out = tmp_path / "run"
    assert Scored.main(["--task", "train", *args(f"data.dataset_path={twin_dataset}", f"trainer.output_dir={out}",
                                                 "trainer.max_steps=2", *TINY)]) == 0
    ckpt = out / "checkpoint-00000002"
    recs = read_records(ckpt / "twin_eval")
    assert len(recs) == 2 and all(r["steps"] == 6 and r["failure"].startswith("horizon reached: not done after 6 "
                                                                                "steps (max_steps 6)")
                                  for r in recs.values())
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    twin = [m for m in logged if "twin/success" in m]
    assert twin and twin[-1]["twin/pick_cube/success"] == 0.0 and twin[-1]["step"] == 2
    # the same checkpoint as a `dostwins eval` submission (served in a child process), resumed on another
    # device setting, and its mean-action baseline
    from dostwins.cli import main as dostwins_main

    ev = tmp_path / "ev"
    common = ["--suite", "demo", "--episodes", "2", "--max-steps", "4", "--no-video"]
    assert dostwins_main(["eval", str(ckpt), *common, "--device", "auto", "--out", str(ev)]) == 0
    assert dostwins_main(["eval", str(ckpt), *common, "--device", "cpu", "--out", str(ev)]) == 0
    assert len((ev / "episodes.jsonl").read_text().splitlines()) == 2  # nothing ran twice
    assert all(r["failure"].startswith("horizon reached") for r in read_records(ev).values())
    base = tmp_path / "base"
    assert dostwins_main(["eval", str(ckpt), *common, "--mean-action", "--out", str(base)]) == 0
    results = json.loads((base / "results.json").read_text())
    assert results["meta"]["policy"] == "mean_action" and results["overall"]["episodes"] == 2
