"""bench/success_table.py (issue 18's success table): the pieces that decide the figures (steps/s of a probe, the
budget's steps, the cells, the Wilson cells), and (slow) its whole pipeline at --tiny size on the CPU: real
collection, training, serving and evaluation, the JSON and table it writes, resuming without redoing a cell, and a
training budget measured by a probe run."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dexvla.train.loop import MetricsLog
from dostwins.eval.results import wilson

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "success_table.py"


def _load():
    spec = importlib.util.spec_from_file_location("success_table", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclasses look their module up there)
    spec.loader.exec_module(mod)
    return mod


st = _load()


def _run(*args: str, timeout: float = 900) -> str:
    res = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res.stdout


def test_probe_rate_is_the_windows_steps_over_their_seconds(tmp_path):
    """A metrics.jsonl as the training loop writes it: the first window (compile) is skipped, and the rate is steps
    over seconds (2 steps in 1 s, then 2 in 0.5 s: 4 / 1.5), not the mean of the windows' rates (3)."""
    log = MetricsLog(tmp_path, enabled=True, tensorboard=False)
    for step, sps in ((2, 100.0), (4, 8.0), (6, 16.0)):
        log.write(step, {"loss": 1.0, "samples_per_s": sps})
    log.write(6, {"twin/pick_cube/success": 0.5})  # a callback's line: no window
    log.close()
    assert st.measure_rate(tmp_path / "metrics.jsonl", samples_per_step=4, skip_until=2) == pytest.approx(4 / 1.5)
    with pytest.raises(ValueError, match="no logged window after step 6"):
        st.measure_rate(tmp_path / "metrics.jsonl", samples_per_step=4, skip_until=6)
    rate = {"steps_per_s": 2.0, "overhead_s": 30.0}
    assert st.steps_for_budget(rate, budget_s=90.0, min_steps=10) == 120  # (90 - 30) s x 2 steps/s
    assert st.steps_for_budget(rate, budget_s=20.0, min_steps=10) == 10  # less than the start-up: the floor


def test_cells_rows_and_their_text(tmp_path):
    s = st.Settings(out=tmp_path, tasks=list(st.TASKS), policies=list(st.ROWS))
    cells = st.cells(s)
    assert len(cells) == 6 * 7 + 1  # six rows on six tasks and the mixture, memvla on push_buttons alone
    assert [c.trained_on for c in cells if c.policy == "memvla"] == ["push_buttons"]
    assert {c.policy for c in cells if c.trained_on == st.MULTI} == set(st.ROWS) - {"memvla"}
    assert st.ROWS["discrete_fast"].sets == ("model.action_tokenizer=fast",)
    assert st.Cell("oft", st.MULTI).eval_tasks(s) == list(st.TASKS)
    assert st.Cell("oft", st.MULTI).eval_dir(s, "stack_cube") == tmp_path / "eval" / "oft" / "multi" / "stack_cube"
    lo, hi = wilson(3, 50)
    assert st.cell_text(3, 50) == f"3/50 [{lo:.0%}, {hi:.0%}]" == "3/50 [2%, 16%]"
    assert st.served_dataset(s, st.Cell("oft", st.MULTI), "aloha_handover") == "aloha_handover"
    assert st.served_dataset(s, st.Cell("oft", st.MULTI), "stack_cube") == ""  # the Panda's: the first dataset's
    assert st.served_dataset(s, st.Cell("oft", "aloha_handover"), "aloha_handover") == ""
    with pytest.raises(SystemExit, match="reaches the evaluation seeds"):
        st.collect(st.Settings(out=tmp_path, tasks=["pick_cube"], policies=["oft"], seed=99_990, demos=20))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The --tiny pipeline, run once: its folder and output."""
    out = tmp_path_factory.mktemp("success_table") / "tiny"
    return out, _run("all", "--tiny", "--out", str(out), "--workers", "1", timeout=1500)


@pytest.mark.slow
def test_tiny_pipeline_writes_the_table_and_json(tiny):
    out, said = tiny
    data = json.loads((out / "success_table.json").read_text())
    cells = {(c["policy"], c["trained_on"], c["task"]): c for c in data["cells"]}
    policies, tasks = st.TINY["policies"], st.TINY["tasks"]
    want = {(p, t, t) for p in policies for t in tasks} | {(p, st.MULTI, t) for p in policies for t in tasks}
    assert set(cells) == want
    for key, c in cells.items():
        assert c["status"] == "ok", (key, c)
        assert c["episodes"] == st.TINY["episodes"] and 0 <= c["successes"] <= c["episodes"]
        assert c["ci95"] == pytest.approx(list(wilson(c["successes"], c["episodes"])))
        assert c["train_steps"] == st.TINY["steps"] and c["train_seconds"] > 0 and c["eval_seconds"] > 0
        assert c["device"].startswith("cpu") and c["eval_workers"] == 1
        ckpt = out / c["checkpoint"]
        assert (ckpt / "model.safetensors").exists() and ckpt.name == f"checkpoint-{st.TINY['steps']:08d}"
        results = json.loads((out / "eval" / key[0] / key[1] / (key[2] if key[1] == st.MULTI else "") /
                              "results.json").read_text())
        assert results["overall"]["episodes"] == st.TINY["episodes"]
        assert results["meta"]["suite"] == st.suite_name(key[2])
    for p in policies:  # the ALOHA task of the mixture was served as its own dataset: its two views, its 14 dims
        ev = json.loads((out / "eval" / p / st.MULTI / "aloha_handover" / "eval.json").read_text())
        assert ev["policy"]["cameras"] == ["top", "right_wrist"] and ev["policy"]["action_dim"] == 14
        assert cells[(p, st.MULTI, "aloha_handover")]["served_dataset"] == "aloha_handover"
        avg = data["multi_average"][p]
        assert avg["episodes"] == len(tasks) * st.TINY["episodes"]
        assert avg["successes"] == sum(cells[(p, st.MULTI, t)]["successes"] for t in tasks)
    md = (out / "success_table.md").read_text()
    assert md in said
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert rows[0] == "| policy | " + " | ".join(tasks) + " | multi-task avg |"
    for p in policies:
        row = next(r for r in rows if r.startswith(f"| {st.ROWS[p].label} |"))
        cell = cells[(p, tasks[0], tasks[0])]
        assert f"| {st.cell_text(cell['successes'], cell['episodes'])} |" in row
        assert row.endswith(f"| {st.cell_text(data['multi_average'][p]['successes'], len(tasks) * 2)} |")
    assert data["meta"]["collect"]["pick_cube"]["demos"] >= 1
    assert (out / "success_table.png").stat().st_size > 0


@pytest.mark.slow
def test_tiny_pipeline_resumes_without_redoing_a_cell(tiny):
    out, _said = tiny
    before = (out / "success_table.json").read_text()
    said = _run("all", "pack", "--tiny", "--out", str(out), "--workers", "1", timeout=300)
    assert "\n$ " not in said and "== train" not in said and "== evaluate" not in said, said
    tasks, policies = len(st.TINY["tasks"]), len(st.TINY["policies"])
    # collected tasks, trained cells (each task and the mixture), evaluations (each task twice: alone and mixed)
    assert said.count("skipping") == tasks + policies * (tasks + 1) + policies * 2 * tasks
    after = json.loads((out / "success_table.json").read_text())
    assert after["cells"] == json.loads(before)["cells"]
    packed = sorted(p.name for p in (out / "pack").iterdir())
    assert packed[-1] == "results.tgz" and packed[0] == "checkpoints_1.tgz"


@pytest.mark.slow
def test_a_budget_becomes_steps_measured_by_a_probe(tiny, tmp_path):
    out, _said = tiny
    shutil.copytree(out / "data", tmp_path / "data")
    shutil.copy(out / "collect.json", tmp_path / "collect.json")
    _run("train", "--tiny", "--steps", "0", "--minutes", "0.2", "--probe-steps", "3", "--min-steps", "2",
         "--policies", "oft", "--tasks", "pick_cube", "--no-multi", "--out", str(tmp_path))
    rate = json.loads((tmp_path / "ckpt" / "oft" / "probe-panda" / "rate.json").read_text())
    assert rate["steps_per_s"] > 0 and rate["probe_steps"] == 3 and rate["samples_per_step"] == 8
    assert not list((tmp_path / "ckpt" / "oft" / "probe-panda").glob("checkpoint-*"))  # a probe keeps no weights
    trained = json.loads((tmp_path / "ckpt" / "oft" / "pick_cube" / "bench_train.json").read_text())
    assert trained["steps"] == st.steps_for_budget(rate, 12.0, 2) and trained["budget_s"] == 12.0
    assert (tmp_path / trained["checkpoint"]).name == f"checkpoint-{trained['steps']:08d}"
