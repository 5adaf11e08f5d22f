"""The success table of issue 18: every policy trained for a fixed wall-clock budget on each task (and once on all
of them), each checkpoint scored on unseen seeded episodes in the twin, success with its Wilson 95% interval.

    python bench/success_table.py collect --out out/success_table           # here, on the CPU: the demos
    python bench/success_table.py train evaluate table --out out/success_table   # on the GPU machine
    python bench/success_table.py all --out out/success_table               # everything in one go
    python bench/success_table.py plan --out out/success_table              # the cells and the GPU time they take
    python bench/success_table.py all --tiny                                # the whole pipeline on the CPU, minutes

Stages (each a process per cell running the command a user runs; every stage skips what it finished before, so a
killed run is resumed by running it again):

- ``collect``: ``dostwins collect`` of ``--demos`` expert episodes per task with its default robot (seeds
  ``--seed``.. ``--seed + demos - 1``, all below the evaluation seeds 100000..), 96x96 views, no simulator state,
  into ``OUT/data/<task>``; prints every dataset's size (what a device call has to carry).
- ``train``: for every policy x task, and per policy one checkpoint on all the tasks (``data.datasets``, equal
  weights, each task's prompts; ALOHA's views cut to the single-arm tasks' count), that policy's example Exp
  (``examples/*_exp.py``) with ``--set`` overrides for the dataset, the device, the steps and
  ``OUT/ckpt/<policy>/<task>`` (``multi`` for the mixture). The trainer has no time limit, so the budget
  ``--minutes`` becomes a step count: a probe run of ``--probe-steps`` steps per policy and arm layout (the
  Panda's tasks, ALOHA's, the mixture) measures the steps per second after the first windows (torch.compile's)
  and the start-up cost, and the run gets ``(budget - start-up) x steps/s`` steps (``--steps`` fixes them
  instead). ``memvla`` trains on the tasks that need memory only (push_buttons; its example's task), and has no
  multi-task row.
- ``evaluate``: ``dostwins eval CKPT --suite task:<task>/<robot> --episodes E --workers (cores - 1) --no-video``
  (the task alone with its default robot and scene, seeds from 100000) into ``OUT/eval/<policy>/<task>``; the
  multi-task checkpoint on every task into ``OUT/eval/<policy>/multi/<task>`` (a task of another robot than the
  mixture's first dataset, ALOHA's, with ``--dataset <task>``).
- ``table``: ``OUT/success_table.md`` (rows the policies, columns the tasks and the multi-task checkpoint's
  average; cells ``k/n [lo%, hi%]``), ``OUT/success_table.json`` (every cell's successes, episodes, interval,
  train steps and seconds, eval seconds, device) and ``OUT/success_table.png`` (when matplotlib is installed).
- ``pack``: ``OUT/pack/results.tgz`` (the table, every results.json, train records and logs) and
  ``OUT/pack/checkpoints.tgz`` (final checkpoints without their optimizer state, re-sealed, as many as fit
  ``--pack-mb``): what a device call can bring back.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python bench/success_table.py` from anywhere: the checkout's packages
    sys.path.insert(0, str(ROOT))

from dostwins.eval.results import load_results, wilson  # noqa: E402
from dostwins.eval.suites import EVAL_SEED  # noqa: E402

TASKS = ("pick_cube", "stack_cube", "fruits_in_basket", "set_plates", "push_buttons", "aloha_handover")
MULTI = "multi"  # the trained_on of a policy's checkpoint on all the tasks
# the views of a dataset with more cameras than the mixture's first, in model order (README, Several datasets)
MIXTURE_VIEWS = {"aloha_handover": ["top", "right_wrist"]}
STAGES = ("collect", "train", "evaluate", "table", "pack")
MAX_PARTS = 4  # checkpoint archives of a pack: with results.tgz, the table's .json and .md and a log, 8 files
CARRY_MB = 15  # what the collected data may weigh to travel to the device machine with the checkout and the wheels
TRAIN_RECORD, PLAN_RECORD, EVAL_RECORD, RATE_RECORD = "bench_train.json", "bench_plan.json", "bench_eval.json", \
    "rate.json"


@dataclass(frozen=True)
class Row:
    """A row of the table: a policy's example Exp, with overrides."""

    name: str
    exp: str  # the example script, relative to the checkout
    label: str
    sets: tuple[str, ...] = ()
    memory_only: bool = False  # trained only on tasks that need memory, and no multi-task checkpoint


ROWS = {r.name: r for r in (
    Row("discrete", "examples/discrete_pick_cube_exp.py", "discrete (256 bins)"),
    Row("discrete_fast", "examples/discrete_pick_cube_exp.py", "discrete (FAST tokens)",
        ("model.action_tokenizer=fast",)),
    Row("cogact", "examples/cogact_pick_cube_exp.py", "CogACT"),
    Row("oft", "examples/oft_pick_cube_exp.py", "OpenVLA-OFT"),
    Row("pi0", "examples/pi0_pick_cube_exp.py", "pi0"),
    Row("pi05", "examples/pi05_pick_cube_exp.py", "pi0.5"),
    Row("memvla", "examples/memvla_push_buttons_exp.py", "MemoryVLA", memory_only=True),
)}

# --tiny: the whole pipeline on a CPU in minutes (what the slow test runs)
TINY = {"tasks": ["pick_cube", "aloha_handover"], "policies": ["oft", "discrete_fast"], "demos": 3, "steps": 3,
        "episodes": 2, "eval_max_steps": 16, "device": "cpu",
        "train_sets": ["trainer.batch_size=8", "data.num_workers=0", "trainer.log_every=1",
                       "optimizer.warmup_steps=1"]}


# ---------------------------------------------------------------------------------------------- settings and cells
@dataclass
class Settings:
    """What a run of the script is asked to do (the command line, resolved)."""

    out: Path
    tasks: list[str]
    policies: list[str]
    demos: int = 50
    seed: int = 0
    size: int = 96
    minutes: float = 15.0
    steps: int | None = None
    probe_steps: int = 60
    min_steps: int = 10
    episodes: int = 50
    eval_max_steps: int | None = None
    workers: int = 1
    device: str = "auto"
    multi: bool = True
    train_sets: list[str] = field(default_factory=list)
    pack_mb: float = 55.0
    part_mb: float = 15.0
    dry_run: bool = False

    @property
    def budget_s(self) -> float:
        return self.minutes * 60.0

    def train_key(self) -> dict[str, Any]:
        """What a finished training cell must have been trained with to count for this run."""
        return {"demos": self.demos, "seed": self.seed, "size": self.size, "steps": self.steps,
                "minutes": None if self.steps else self.minutes, "probe_steps": None if self.steps else
                self.probe_steps, "train_sets": self.train_sets}


@dataclass(frozen=True)
class Cell:
    """One checkpoint: a policy trained on one task or on the mixture of all (``MULTI``)."""

    policy: str
    trained_on: str

    def ckpt_dir(self, s: Settings) -> Path:
        return s.out / "ckpt" / self.policy / self.trained_on

    def eval_tasks(self, s: Settings) -> list[str]:
        return list(s.tasks) if self.trained_on == MULTI else [self.trained_on]

    def eval_dir(self, s: Settings, task: str) -> Path:
        base = s.out / "eval" / self.policy / self.trained_on
        return base / task if self.trained_on == MULTI else base


def default_robot(task: str) -> str:
    from dostwins.tasks.base import get_task

    return get_task(task).robots[0]


def needs_memory(task: str) -> bool:
    from dostwins.tasks.base import get_task

    return bool(get_task(task).needs_memory)


def cells(s: Settings) -> list[Cell]:
    """Every checkpoint of the run, in training order (row by row, the multi-task one last in its row)."""
    out = []
    for name in s.policies:
        row = ROWS[name]
        out += [Cell(name, t) for t in s.tasks if not row.memory_only or needs_memory(t)]
        if s.multi and not row.memory_only and len(s.tasks) > 1:
            out.append(Cell(name, MULTI))
    return out


def layout(cell: Cell) -> str:
    """What a probe's steps/s stands for: the robot of the cell's task (its views and dims), or the mixture."""
    return MULTI if cell.trained_on == MULTI else default_robot(cell.trained_on)


# ---------------------------------------------------------------------------------------------- small helpers
def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as e:
        raise SystemExit(f"error: {path}: not valid JSON ({e}); delete it to redo its stage") from None


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def run(cmd: list[str], log: Path, timeout: float | None = None, dry_run: bool = False) -> tuple[int, float]:
    """Run ``cmd`` from the checkout's root, its output appended to ``log``; (exit status, seconds). 124 when it ran
    past ``timeout``."""
    print("$ " + shlex.join(cmd), flush=True)
    if dry_run:
        return 0, 0.0
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    with open(log, "ab") as f:
        f.write(f"\n$ {shlex.join(cmd)}\n".encode())
        f.flush()
        try:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=env, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    took = time.perf_counter() - t0
    print(f"   exit {rc}, {took:.0f} s (log: {log})", flush=True)
    return rc, took


def log_tail(log: Path, lines: int = 5) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").strip().splitlines()[-lines:])
    except FileNotFoundError:
        return ""


def resolved_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def device_name(device: str) -> str:
    """The training device in words: the GPU's name, or the CPU's."""
    if resolved_device(device).startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(0)
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def default_workers() -> int:
    return max(1, (os.cpu_count() or 2) - 1)


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


# ---------------------------------------------------------------------------------------------- collect
def collect(s: Settings) -> dict[str, Any]:
    """``dostwins collect`` per task into ``OUT/data/<task>`` (skipped when ``OUT/collect.json`` records it with the
    same settings); returns that record."""
    if s.seed + s.demos > EVAL_SEED:
        raise SystemExit(f"error: --seed {s.seed} + --demos {s.demos} reaches the evaluation seeds ({EVAL_SEED}..): "
                         "the demos must stay unseen by the evaluation")
    path = s.out / "collect.json"
    record = read_json(path) or {}
    for task in s.tasks:
        want = {"episodes": s.demos, "seed": s.seed, "size": [s.size, s.size], "robot": default_robot(task)}
        if (record.get(task) or {}).get("settings") == want and (s.out / "data" / task / "meta.json").exists():
            print(f"collect {task}: done ({record[task]['demos']} demos), skipping")
            continue
        dest = s.out / "data" / task
        cmd = [sys.executable, "-m", "dostwins", "collect", "--task", task, "--episodes", str(s.demos),
               "--seed", str(s.seed), "--size", str(s.size), str(s.size), "--workers", str(s.workers),
               "--no-sim", "--out", str(dest)]
        rc, took = run(cmd, s.out / "logs" / f"collect_{task}.log", dry_run=s.dry_run)
        if s.dry_run:
            continue
        if rc != 0:
            log = log_tail(s.out / "logs" / f"collect_{task}.log")
            raise SystemExit(f"error: collect {task} failed (exit {rc}):\n{log}")
        from dexvla.data.reader import DexdataReader

        reader = DexdataReader(dest)
        record[task] = {"settings": want, "demos": reader.num_episodes, "frames": len(reader),
                        "seconds": round(took, 1), "bytes": folder_bytes(dest)}
        reader.close()
        write_json(path, record)
    if record:
        total = sum(r["bytes"] for t, r in record.items() if t in s.tasks)
        for t in s.tasks:
            if t in record:
                r = record[t]
                print(f"  {t:<18} {r['demos']:>4} demos {r['frames']:>7} frames {r['bytes'] / 1e6:7.1f} MB")
        verdict = "fits" if total / 1e6 <= CARRY_MB else "does NOT fit"
        print(f"  data: {total / 1e6:.1f} MB in {s.out / 'data'} ({verdict} the ~{CARRY_MB} MB a device call has left "
              "for it: 64 MiB in all, less the checkout and .whl/site.tar.xz, bench/success_table.sh)")
    return record


# ---------------------------------------------------------------------------------------------- train
def dataset_sets(s: Settings, cell: Cell) -> list[str]:
    """The ``--set`` overrides that point the Exp at the cell's data."""
    if cell.trained_on != MULTI:
        return ["--set", f"data.dataset_path={s.out / 'data' / cell.trained_on}"]
    return ["--set", "data.dataset_path=", "--set", f"data.datasets={json.dumps(mixture(s))}"]


def mixture(s: Settings) -> list[dict[str, Any]]:
    """``data.datasets`` of the multi-task checkpoint: every task's data at weight 1, each giving the model as many
    views as the first (a dataset with more names them in MIXTURE_VIEWS, else its first cameras)."""
    metas = {}
    for t in s.tasks:
        meta = read_json(s.out / "data" / t / "meta.json")
        if meta is None and not s.dry_run:
            raise SystemExit(f"error: {s.out / 'data' / t / 'meta.json'}: no data for {t} (run the collect stage)")
        metas[t] = [c["name"] for c in (meta or {}).get("cameras", [])]
    views = len(metas[s.tasks[0]])
    entries = []
    for t in s.tasks:
        entry: dict[str, Any] = {"path": str(s.out / "data" / t), "weight": 1}
        if len(metas[t]) > views:
            keys = MIXTURE_VIEWS.get(t, metas[t][:views])
            if len(keys) != views:
                raise SystemExit(f"error: mixture: {t} would give {len(keys)} views, {s.tasks[0]} gives {views}")
            entry["image_keys"] = keys
        elif len(metas[t]) < views:
            raise SystemExit(f"error: mixture: {t} has {len(metas[t])} cameras, fewer than {s.tasks[0]}'s {views}: "
                             "put the task with the fewest views first in --tasks")
        entries.append(entry)
    return entries


def train_command(s: Settings, cell: Cell, out: Path, steps: int, save_every: int, extra: list[str]) -> list[str]:
    row = ROWS[cell.policy]
    return [sys.executable, str(ROOT / row.exp), "--task", "train", *(a for kv in row.sets for a in ("--set", kv)),
            *dataset_sets(s, cell), "--set", f"trainer.output_dir={out}",
            "--set", f"trainer.device={resolved_device(s.device)}", "--set", f"trainer.max_steps={steps}",
            "--set", f"trainer.save_every={save_every}", "--set", "trainer.save_total_limit=1",
            *(a for kv in s.train_sets for a in ("--set", kv)), *extra]


def measure_rate(metrics: Path, samples_per_step: int, skip_until: int) -> float:
    """Optimizer steps per second of a run's ``metrics.jsonl`` over its logged windows after step ``skip_until`` (the
    first ones hold torch.compile and the loaders' start): their steps over their seconds, each window's seconds
    being its samples over its ``samples_per_s``."""
    rows = [json.loads(x) for x in metrics.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "samples_per_s" in r]  # (a callback's lines have none)
    steps = seconds = 0.0
    for prev, r in zip([{"step": 0}] + rows, rows):
        if prev["step"] >= skip_until and r["samples_per_s"] > 0:
            n = r["step"] - prev["step"]
            steps, seconds = steps + n, seconds + n * samples_per_step / r["samples_per_s"]
    if not steps:
        raise ValueError(f"{metrics}: no logged window after step {skip_until} to measure steps/s from")
    return steps / seconds


def steps_for_budget(rate: dict[str, float], budget_s: float, min_steps: int) -> int:
    """The steps that fill ``budget_s`` of a run's wall time: (budget - start-up) x steps/s, at least ``min_steps``."""
    return max(min_steps, int((budget_s - rate["overhead_s"]) * rate["steps_per_s"]))


def probe(s: Settings, cell: Cell) -> dict[str, Any]:
    """Steps/s and start-up seconds of the cell's policy on the cell's layout (:func:`layout`), measured once by a
    run of ``--probe-steps`` steps into ``OUT/ckpt/<policy>/probe-<layout>`` (its checkpoint removed after)."""
    from dexvla.checkpoint_files import EXP_FILE, latest_checkpoint, read_json_file

    folder = s.out / "ckpt" / cell.policy / f"probe-{layout(cell)}"
    done = read_json(folder / RATE_RECORD)
    if done is not None and done.get("probe_steps") == s.probe_steps and done.get("train_sets") == s.train_sets:
        return done
    if folder.exists():
        shutil.rmtree(folder)
    log_every = max(1, s.probe_steps // 6)
    cmd = train_command(s, cell, folder, s.probe_steps, s.probe_steps, [])
    cmd += ["--set", f"trainer.log_every={log_every}"]
    rc, took = run(cmd, folder.parent / f"probe-{layout(cell)}.log", timeout=max(900.0, 3 * s.budget_s),
                   dry_run=s.dry_run)
    if s.dry_run:
        return {"steps_per_s": 1.0, "overhead_s": 0.0}
    if rc != 0:
        raise RuntimeError(f"probe run failed (exit {rc}): {log_tail(folder.parent / f'probe-{layout(cell)}.log')}")
    ckpt = latest_checkpoint(folder)
    trainer = read_json_file(ckpt, EXP_FILE)["config"]["trainer"]
    per_step = int(trainer["batch_size"]) * int(trainer["grad_accum"])
    steps_per_s = measure_rate(folder / "metrics.jsonl", per_step, skip_until=s.probe_steps // 3)
    overhead = max(0.0, took - s.probe_steps / steps_per_s)
    record = {"layout": layout(cell), "probed_on": cell.trained_on, "probe_steps": s.probe_steps,
              "probe_seconds": round(took, 1), "steps_per_s": steps_per_s, "overhead_s": round(overhead, 1),
              "samples_per_step": per_step, "train_sets": s.train_sets, "device": device_name(s.device)}
    shutil.rmtree(ckpt)  # the weights of a probe are of no use; its metrics and record stay
    write_json(folder / RATE_RECORD, record)
    print(f"   probe {cell.policy} on {layout(cell)}: {steps_per_s:.2f} steps/s, start-up {overhead:.0f} s")
    return record


def train_cell(s: Settings, cell: Cell) -> dict[str, Any] | None:
    """Train one cell unless ``bench_train.json`` says it is done; returns that record (None on failure)."""
    from dexvla.checkpoint_files import checkpoint_step, is_complete, latest_checkpoint

    out = cell.ckpt_dir(s)
    key = s.train_key() | ({"mixture": s.tasks} if cell.trained_on == MULTI else {})
    done = read_json(out / TRAIN_RECORD)
    if done is not None:
        if done.get("settings") != key:
            raise SystemExit(f"error: {out / TRAIN_RECORD}: trained with other settings ({done.get('settings')}, "
                             f"now {key}): use another --out, or delete {out} to train it again")
        print(f"train {cell.policy} on {cell.trained_on}: done ({done['steps']} steps), skipping")
        return done
    plan = read_json(out / PLAN_RECORD)
    if plan is not None and plan.get("settings") != key:
        raise SystemExit(f"error: {out / PLAN_RECORD}: a run with other settings is under way ({plan.get('settings')}, "
                         f"now {key}): use another --out, or delete {out}")
    if plan is None:
        rate = None if s.steps else probe(s, cell)
        steps = s.steps or steps_for_budget(rate, s.budget_s, s.min_steps)
        plan = {"settings": key, "steps": steps, "rate": rate, "budget_s": None if s.steps else s.budget_s,
                "seconds": 0.0, "attempts": 0}
        if not s.dry_run:
            write_json(out / PLAN_RECORD, plan)
    steps = plan["steps"]
    resume = latest_checkpoint(out) is not None
    print(f"\n== train {cell.policy} on {cell.trained_on}: {steps} steps" + (" (resuming)" if resume else ""))
    cmd = train_command(s, cell, out, steps, max(1, math.ceil(steps / 4)), ["--resume"] if resume else [])
    timeout = None if s.steps else max(900.0, 3 * s.budget_s)
    rc, took = run(cmd, out / "train.log", timeout=timeout, dry_run=s.dry_run)
    if s.dry_run:
        return None
    plan["seconds"] += took
    plan["attempts"] += 1
    write_json(out / PLAN_RECORD, plan)
    ckpt = latest_checkpoint(out)
    if rc != 0 or ckpt is None or checkpoint_step(ckpt) != steps or not is_complete(ckpt):
        print(f"   FAILED: train {cell.policy} on {cell.trained_on} (exit {rc}); rerun to resume:\n"
              f"{log_tail(out / 'train.log')}", flush=True)
        return None
    record = {"policy": cell.policy, "trained_on": cell.trained_on, "settings": key, "steps": steps,
              "seconds": round(plan["seconds"], 1), "attempts": plan["attempts"], "budget_s": plan["budget_s"],
              "rate": plan["rate"], "checkpoint": str(ckpt.relative_to(s.out)), "device": device_name(s.device)}
    write_json(out / TRAIN_RECORD, record)
    return record


def train(s: Settings) -> list[Cell]:
    """Train every cell; returns those that failed."""
    failed = [c for c in cells(s) if train_cell(s, c) is None and not s.dry_run]
    for c in failed:
        print(f"train failed: {c.policy} on {c.trained_on} (log: {c.ckpt_dir(s) / 'train.log'})")
    return failed


# ---------------------------------------------------------------------------------------------- evaluate
def suite_name(task: str) -> str:
    """The one-task suite of ``task`` with its default robot and scene (dostwins eval --suite task:<task>/<robot>)."""
    return f"task:{task}/{default_robot(task)}"


def served_dataset(s: Settings, cell: Cell, task: str) -> str:
    """The dataset to serve the cell's checkpoint with for ``task`` (``dostwins eval --dataset``): "" (the first) but
    for a multi-task checkpoint on a task of another robot than its first dataset's; its name (the folder's)."""
    if cell.trained_on != MULTI or default_robot(task) == default_robot(s.tasks[0]):
        return ""
    return task


def evaluate_cell(s: Settings, cell: Cell) -> list[str]:
    """Score the cell's checkpoint on its tasks, each skipped when its ``bench_eval.json`` says it is done; the tasks
    that failed."""
    trained = read_json(cell.ckpt_dir(s) / TRAIN_RECORD)
    if trained is None:
        print(f"evaluate {cell.policy} on {cell.trained_on}: not trained, skipping")
        return []
    ckpt = s.out / trained["checkpoint"]
    failed = []
    for task in cell.eval_tasks(s):
        dest = cell.eval_dir(s, task)
        want = {"checkpoint": trained["checkpoint"], "episodes": s.episodes, "max_steps": s.eval_max_steps}
        done = read_json(dest / EVAL_RECORD)
        before = done["seconds"] if done is not None and done.get("settings") == want else 0.0
        if done is not None and done.get("settings") == want and done.get("complete"):
            print(f"evaluate {cell.policy}/{cell.trained_on} on {task}: done, skipping")
            continue
        dataset = served_dataset(s, cell, task)
        print(f"\n== evaluate {cell.policy} ({cell.trained_on}) on {task}"
              + (f", serving its dataset {dataset}" if dataset else ""))
        cmd = [sys.executable, "-m", "dostwins.cli", "eval", str(ckpt), "--suite", suite_name(task), "--out", str(dest),
               "--episodes", str(s.episodes), "--workers", str(s.workers), "--device", s.device, "--no-video",
               *(["--dataset", dataset] if dataset else []),
               *(["--max-steps", str(s.eval_max_steps)] if s.eval_max_steps else [])]
        log = s.out / "logs" / f"eval_{cell.policy}_{cell.trained_on}_{task}.log"
        rc, took = run(cmd, log, dry_run=s.dry_run)
        if s.dry_run:
            continue
        if dest.exists():  # the time spent, also by an evaluation that is resumed later
            write_json(dest / EVAL_RECORD, {"settings": want, "complete": rc == 0, "seconds": round(before + took, 1),
                                            "workers": s.workers, "device": device_name(s.device),
                                            "dataset": dataset or None})
        if rc != 0:
            print(f"   FAILED (exit {rc}; 4: episodes not run, rerun to resume):\n{log_tail(log)}", flush=True)
            failed.append(f"{cell.policy}/{cell.trained_on}/{task}")
    return failed


def evaluate(s: Settings) -> list[str]:
    failed = [f for c in cells(s) for f in evaluate_cell(s, c)]
    for f in failed:
        print(f"evaluate failed: {f}")
    return failed


# ---------------------------------------------------------------------------------------------- table
def cell_text(k: int, n: int) -> str:
    """``k/n [lo%, hi%]``: successes, episodes and the Wilson 95% interval."""
    lo, hi = wilson(k, n)
    return f"{k}/{n} [{lo:.0%}, {hi:.0%}]"


def gather(s: Settings) -> dict[str, Any]:
    """Every cell's figures, from the records the stages wrote."""
    rows = []
    for cell in cells(s):
        trained = read_json(cell.ckpt_dir(s) / TRAIN_RECORD) or {}
        for task in cell.eval_tasks(s):
            entry: dict[str, Any] = {"policy": cell.policy, "label": ROWS[cell.policy].label,
                                     "trained_on": cell.trained_on, "task": task,
                                     "train_steps": trained.get("steps"), "train_seconds": trained.get("seconds"),
                                     "train_budget_s": trained.get("budget_s"), "device": trained.get("device"),
                                     "checkpoint": trained.get("checkpoint")}
            ev = read_json(cell.eval_dir(s, task) / EVAL_RECORD)
            res_path = cell.eval_dir(s, task) / "results.json"
            if not trained:
                entry["status"] = "not trained"
            elif ev is None or not ev.get("complete") or not res_path.exists():
                entry["status"] = "not evaluated"
            else:
                t = load_results(res_path)["overall"]
                k, n = int(t["successes"]), int(t["episodes"])
                entry |= {"status": "ok", "successes": k, "episodes": n, "success_rate": k / n if n else 0.0,
                          "ci95": list(wilson(k, n)), "eval_seconds": ev["seconds"], "eval_workers": ev["workers"],
                          "eval_device": ev["device"], "served_dataset": ev.get("dataset")}
            rows.append(entry)
    multi = {}
    for name in s.policies:
        mine = [r for r in rows if r["policy"] == name and r["trained_on"] == MULTI and r["status"] == "ok"]
        if mine:
            k, n = sum(r["successes"] for r in mine), sum(r["episodes"] for r in mine)
            multi[name] = {"successes": k, "episodes": n, "success_rate": k / n if n else 0.0,
                           "ci95": list(wilson(k, n)), "tasks": len(mine), "of_tasks": len(s.tasks)}
    return {"cells": rows, "multi_average": multi}


def markdown(s: Settings, data: dict[str, Any], meta: dict[str, Any]) -> str:
    """The two tables: single-task checkpoints (with the multi-task checkpoint's average in the last column) and the
    multi-task checkpoints per task."""
    def lookup(policy: str, trained_on: str, task: str) -> str:
        for r in data["cells"]:
            if (r["policy"], r["trained_on"], r["task"]) == (policy, trained_on, task):
                return cell_text(r["successes"], r["episodes"]) if r["status"] == "ok" else r["status"]
        return "-"

    head = "| policy | " + " | ".join(s.tasks) + " | multi-task avg |"
    rule = "|---" * (len(s.tasks) + 2) + "|"
    lines = ["Single-task checkpoints (one per policy x task); last column: the policy's multi-task checkpoint, "
             "all its tasks' episodes pooled.", "", head, rule]
    for name in s.policies:
        avg = data["multi_average"].get(name)
        last = cell_text(avg["successes"], avg["episodes"]) if avg else "-"
        lines.append(f"| {ROWS[name].label} | " + " | ".join(lookup(name, t, t) for t in s.tasks) + f" | {last} |")
    if any(r["trained_on"] == MULTI for r in data["cells"]):
        lines += ["", "Multi-task checkpoints (one per policy, trained on all the tasks), per task.", "",
                  "| policy | " + " | ".join(s.tasks) + " |", "|---" * (len(s.tasks) + 1) + "|"]
        for name in s.policies:
            if not ROWS[name].memory_only:
                lines.append(f"| {ROWS[name].label} | " + " | ".join(lookup(name, MULTI, t) for t in s.tasks) + " |")
    budget = f"{s.steps} steps" if s.steps else f"{s.minutes:g} min"
    lines += ["", f"Cells: successes/episodes [Wilson 95%]. {s.demos} demos per task (seeds {s.seed}..), "
              f"{s.size}x{s.size} views; training {budget} per checkpoint on {meta['train_device']}; "
              f"{s.episodes} episodes per task (seeds {EVAL_SEED}..)"
              + (f", at most {s.eval_max_steps} steps" if s.eval_max_steps else "")
              + f", {s.workers} eval workers. Commit {meta['commit'] or '?'}, {meta['date']}."]
    return "\n".join(lines) + "\n"


def plot(s: Settings, data: dict[str, Any], path: Path) -> bool:
    """Grouped bars: success per task (single-task checkpoints) and the multi-task average, Wilson intervals as
    error bars. False (and a printed note) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("note: matplotlib is not installed here: no plot (the table and JSON are written)")
        return False
    columns = list(s.tasks) + ["multi-task avg"]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(columns)), 3.8))
    width = 0.8 / max(1, len(s.policies))
    for i, name in enumerate(s.policies):
        xs, ys, err = [], [], [[], []]
        for j, col in enumerate(columns):
            if col == "multi-task avg":
                got = data["multi_average"].get(name)
            else:
                got = next((r for r in data["cells"] if r["policy"] == name and r["trained_on"] == col
                            and r["task"] == col and r["status"] == "ok"), None)
            if got is None:
                continue
            p, (lo, hi) = got["success_rate"], got["ci95"]
            xs.append(j + (i - (len(s.policies) - 1) / 2) * width)
            ys.append(100 * p)
            err[0].append(100 * (p - lo))
            err[1].append(100 * (hi - p))
        ax.bar(xs, ys, width, yerr=err, capsize=2, label=ROWS[name].label)
    ax.set_xticks(range(len(columns)), columns, rotation=20, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=min(4, len(s.policies)))
    ax.set_title(f"success on {s.episodes} unseen seeds per task, Wilson 95% intervals")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def table(s: Settings, argv: list[str]) -> dict[str, Any]:
    """Write ``OUT/success_table.{json,md,png}``; returns the JSON."""
    data = gather(s)
    devices = sorted({r["device"] for r in data["cells"] if r.get("device")})
    meta = {"command": " ".join(["python", "bench/success_table.py", *argv]),
            "date": time.strftime("%Y-%m-%d %H:%M %Z"), "commit": commit(), "python": platform.python_version(),
            "train_device": ", ".join(devices) or device_name(s.device), "cores": os.cpu_count(),
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()},
            "collect": read_json(s.out / "collect.json") or {}}
    result = {"meta": meta, **data}
    write_json(s.out / "success_table.json", result)
    md = markdown(s, data, meta)
    (s.out / "success_table.md").write_text(md)
    plotted = plot(s, data, s.out / "success_table.png")
    print("\n" + md)
    print(f"wrote {s.out / 'success_table.json'}, {s.out / 'success_table.md'}"
          + (f", {s.out / 'success_table.png'}" if plotted else ""))
    return result


# ---------------------------------------------------------------------------------------------- pack
def pack(s: Settings) -> list[Path]:
    """What a device call can bring back (at most 8 files of 16 MiB): ``OUT/pack/results.tgz`` (the table, every
    record, results.json, metrics and log: everything but the data and the checkpoints) and
    ``OUT/pack/checkpoints_<i>.tgz`` (at most MAX_PARTS), each at most ``--part-mb``, together at most ``--pack-mb``:
    the final checkpoints without ``trainer_state/`` (their manifest rewritten, so ``--verify`` passes), the
    multi-task ones first, then row by row, as many as fit. Returns the archives."""
    from dexvla.checkpoint_files import TRAINER_STATE, write_manifest

    dest = s.out / "pack"
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    small = [p for p in sorted(s.out.rglob("*")) if p.is_file() and dest not in p.parents
             and p.relative_to(s.out).parts[0] != "data"
             and not any(q.startswith("checkpoint-") for q in p.relative_to(s.out).parts)]
    archives = [dest / "results.tgz"]
    with tarfile.open(archives[0], "w:gz") as tar:
        for p in small:
            tar.add(p, arcname=str(p.relative_to(s.out)))
    print(f"wrote {archives[0]} ({archives[0].stat().st_size / 1e6:.1f} MB, {len(small)} files)")
    staging = dest / "staging"
    parts: list[list[str]] = [[]]
    part_bytes, total, skipped = 0, 0, []
    for cell in sorted(cells(s), key=lambda c: c.trained_on != MULTI):
        trained = read_json(cell.ckpt_dir(s) / TRAIN_RECORD)
        if trained is None:
            continue
        rel = trained["checkpoint"]
        shutil.copytree(s.out / rel, staging / rel, ignore=shutil.ignore_patterns(TRAINER_STATE))
        write_manifest(staging / rel)
        nbytes = folder_bytes(staging / rel)
        if (total + nbytes) / 1e6 > s.pack_mb or nbytes / 1e6 > s.part_mb:
            skipped.append(rel)
            continue
        if (part_bytes + nbytes) / 1e6 > s.part_mb:
            if len(parts) == MAX_PARTS:
                skipped.append(rel)
                continue
            parts.append([])
            part_bytes = 0
        parts[-1].append(rel)
        part_bytes, total = part_bytes + nbytes, total + nbytes
    for i, members in enumerate(p for p in parts if p):
        archives.append(dest / f"checkpoints_{i + 1}.tgz")
        with tarfile.open(archives[-1], "w:gz") as tar:
            for rel in members:
                tar.add(staging / rel, arcname=rel)
        print(f"wrote {archives[-1]} ({archives[-1].stat().st_size / 1e6:.1f} MB): {', '.join(members)}")
    shutil.rmtree(staging, ignore_errors=True)
    if skipped:
        print(f"left out of the pack (over --pack-mb / --part-mb): {', '.join(skipped)}")
    return archives


# ---------------------------------------------------------------------------------------------- plan
def plan(s: Settings) -> None:
    """The cells and what they cost: train runs x budget, evaluations x episodes."""
    cs = cells(s)
    evals = sum(len(c.eval_tasks(s)) for c in cs)
    layouts = {(c.policy, layout(c)) for c in cs}
    for c in cs:
        print(f"  {c.policy:<14} trained on {c.trained_on:<17} evaluated on {', '.join(c.eval_tasks(s))}")
    probes = f"{len(layouts)} probes of {s.probe_steps} steps" if not s.steps else f"{s.steps} steps each"
    print(f"{len(cs)} checkpoints ({probes}), {evals} evaluations of {s.episodes} episodes "
          f"({evals * s.episodes} episodes)")
    if not s.steps:
        print(f"training: {len(cs)} x {s.minutes:g} min = {len(cs) * s.minutes / 60:.1f} h, plus the probes")


# ---------------------------------------------------------------------------------------------- command line
def parse(argv: list[str]) -> tuple[list[str], Settings]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("stages", nargs="+", choices=(*STAGES, "all", "plan"),
                   help="what to run, in order; all = collect train evaluate table")
    p.add_argument("--out", type=Path, default=None, help="where everything goes (default: out/success_table, "
                                                           "--tiny: out/success_table_tiny)")
    p.add_argument("--tasks", nargs="+", default=None, choices=TASKS, metavar="TASK",
                   help=f"tasks (default: {' '.join(TASKS)})")
    p.add_argument("--policies", nargs="+", default=None, choices=list(ROWS), metavar="POLICY",
                   help=f"rows (default: {' '.join(ROWS)})")
    p.add_argument("--demos", type=int, default=None, help="expert episodes attempted per task (default: 50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first demo (default: 0)")
    p.add_argument("--size", type=int, default=96, help="every view's width and height in pixels (default: 96, "
                                                        "the examples' model.vlm.image_size)")
    p.add_argument("--minutes", type=float, default=15.0, help="wall-clock budget of each training run (default: 15)")
    p.add_argument("--steps", type=int, default=None, help="train every checkpoint this many steps instead of a "
                                                           "budget (no probe; 0: the budget, also with --tiny)")
    p.add_argument("--probe-steps", type=int, default=60, help="steps of the probe run that measures steps/s "
                                                               "(default: 60)")
    p.add_argument("--min-steps", type=int, default=10, help="fewest steps a budget gives (default: 10)")
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per task (default: 50)")
    p.add_argument("--eval-max-steps", type=int, default=None, help="cap every evaluation episode at N steps "
                                                                    "(default: the task's horizon)")
    p.add_argument("--workers", type=int, default=None, help="collect and eval worker processes (default: this "
                                                             "machine's cores - 1)")
    p.add_argument("--device", default=None, help="training and serving device: auto | cuda | cpu (default: auto)")
    p.add_argument("--no-multi", action="store_true", help="no multi-task checkpoints")
    p.add_argument("--set", dest="train_sets", action="append", default=None, metavar="PATH=VALUE",
                   help="a training override for every run (repeatable), e.g. --set data.num_workers=8")
    p.add_argument("--pack-mb", type=float, default=55.0, help="pack: the checkpoints' size at most, MB (default: 55)")
    p.add_argument("--part-mb", type=float, default=15.0, help="pack: one archive's size at most, MB (default: 15; a "
                                                               "device call brings back files of 16 MiB at most)")
    p.add_argument("--tiny", action="store_true", help="a CPU check of the whole pipeline in minutes: "
                                                       f"{TINY['tasks']}, {TINY['policies']}, {TINY['demos']} demos, "
                                                       f"{TINY['steps']} steps, {TINY['episodes']} episodes")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run none")
    a = p.parse_args(argv)
    tiny = TINY if a.tiny else {}

    def pick(name: str, default: Any) -> Any:  # noqa: ANN401 - a flag's value, given > --tiny's > the default
        given = getattr(a, name)
        return given if given is not None else tiny.get(name, default)

    stages = [st for x in a.stages for st in (("collect", "train", "evaluate", "table") if x == "all" else (x,))]
    s = Settings(out=(a.out or Path("out/success_table_tiny" if a.tiny else "out/success_table")).resolve(),
                 tasks=list(pick("tasks", TASKS)), policies=list(pick("policies", list(ROWS))),
                 demos=pick("demos", 50), seed=a.seed, size=a.size, minutes=a.minutes,
                 steps=pick("steps", None) or None, probe_steps=a.probe_steps, min_steps=a.min_steps,
                 episodes=pick("episodes", 50),
                 eval_max_steps=pick("eval_max_steps", None), workers=a.workers or default_workers(),
                 device=pick("device", "auto"), multi=not a.no_multi,
                 train_sets=list(tiny.get("train_sets", [])) + list(a.train_sets or []), pack_mb=a.pack_mb,
                 part_mb=a.part_mb,
                 dry_run=a.dry_run)
    if len(set(s.tasks)) != len(s.tasks) or len(set(s.policies)) != len(s.policies):
        p.error("--tasks and --policies: each at most once")
    for flag, v in (("--demos", s.demos), ("--episodes", s.episodes), ("--probe-steps", s.probe_steps),
                    ("--workers", s.workers), ("--min-steps", s.min_steps)):
        if v < 1:
            p.error(f"{flag} must be >= 1, got {v}")
    if a.steps is not None and a.steps < 0:
        p.error(f"--steps must be >= 0, got {a.steps}")
    if not s.steps and s.minutes <= 0:
        p.error(f"--minutes must be > 0, got {s.minutes}")
    return stages, s


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    stages, s = parse(argv)
    s.out.mkdir(parents=True, exist_ok=True)
    bad: list[str] = []
    for stage in stages:
        t0 = time.perf_counter()
        print(f"\n##### {stage} ({s.out})", flush=True)
        if stage == "plan":
            plan(s)
        elif stage == "collect":
            collect(s)
        elif stage == "train":
            bad += [f"train {c.policy}/{c.trained_on}" for c in train(s)]
        elif stage == "evaluate":
            bad += [f"evaluate {f}" for f in evaluate(s)]
        elif stage == "table" and not s.dry_run:
            table(s, argv)
        elif stage == "pack" and not s.dry_run:
            pack(s)
        print(f"##### {stage}: {time.perf_counter() - t0:.0f} s", flush=True)
    if bad:
        print(f"{len(bad)} cell(s) failed (rerun the same command to retry them): {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
