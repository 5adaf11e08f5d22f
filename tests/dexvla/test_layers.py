"""The import layers, checked on what importing each module loads: every package and module of dexvla and dostwins
is imported in a process of its own, one that had loaded no module of either project, and its ``sys.modules`` is
read back (tests/dexvla/_import_each.py).

Inside dexvla, layers import downwards only: the leaves (``fields``, ``config``: the config sections, and
``policies.types``: the policy contract and DatasetInfo) <- ``data`` (and ``checkpoint_files``) <- ``models`` <-
``policies`` <- ``train`` <- ``serve`` <- ``exp`` <- the command line. dexvla never imports dostwins; dostwins takes
only the data layer, the serving client and protocol, and the policy types of dexvla."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest
from ..source import parse_file

REPO = Path(__file__).resolve().parents[2]
HELPER = Path(__file__).with_name("_import_each.py")
# one xdist worker runs them all (make test: --dist loadgroup), so the module-scoped import of every module (~45 s)
# happens once, not once per worker
pytestmark = pytest.mark.xdist_group("layers")

LEAVES = ("dexvla", "dexvla.fields", "dexvla.config", "dexvla.progress", "dexvla.policies.types")
LAYERS = (("dexvla.data", "dexvla.checkpoint_files"), ("dexvla.models",), ("dexvla.policies",), ("dexvla.train",),
          ("dexvla.serve",), ("dexvla.exp",), ("dexvla.cli",))
POLICY_MODULES = ("dexvla.policies.base", "dexvla.policies.registry", "dexvla.policies.cogact",
                  "dexvla.policies.discrete", "dexvla.policies.memvla", "dexvla.policies.oft", "dexvla.policies.pi0",
                  "dexvla.policies.pi05")
# what dostwins may import of dexvla (and, loaded with it, the leaves and package inits)
FOR_DOSTWINS = ("dexvla.data", "dexvla.serve.client", "dexvla.serve.protocol", "dexvla.policies.types",
                "dexvla.progress")
# dostwins.eval.callback (TwinEvalCallback, run by training on each checkpoint) loads the checkpoint as a Policy and
# serves it in the training process for the twin evaluation to query: the policy runtime (with the models it
# builds) and the server, inside on_checkpoint. Nothing of training or of the Exp layer.
FOR_THE_CALLBACK = ("dexvla.policies.runtime", "dexvla.serve.server")
# dostwins.eval.in_process (`dostwins eval --in-process`) loads a submission as `dexvla serve` loads it (serve.cli's
# load_servable) and answers the twins' requests with it in the evaluator's process (a stateful policy through the
# server's InferenceQueue), inside its functions. The same rule as the callback's.
IN_PROCESS = {"dostwins.eval.callback": FOR_THE_CALLBACK, "dostwins.eval.in_process": ("dexvla.serve.cli",
                                                                                       "dexvla.serve.server")}
NOT_FOR_THE_CALLBACK = ("dexvla.train", "dexvla.exp", "dexvla.cli")
# third-party packages a module below serving must not load for nothing
TORCH_FREE = ("dexvla.config", "dexvla.fields", "dexvla.policies.types", "dexvla.checkpoint_files",
              "dexvla.policies.checkpoint", "dexvla.serve.scripted", "dexvla.serve.cli")


def module_names(package: str) -> list[str]:
    names = []
    for path in sorted((REPO / package).rglob("*.py")):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__main__":  # runs the command line when imported
            continue
        if parts[-1].endswith("_worker") and "external" in parts:  # run by another project's Python, not ours
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def layer(module: str) -> int:
    if module in LEAVES:
        return 0
    for rank, prefixes in enumerate(LAYERS, start=1):
        if any(within(module, p) for p in prefixes):
            return rank
    raise AssertionError(f"{module}: in no layer (add it to LAYERS)")


def bare_packages() -> set[str]:
    """Packages whose __init__ imports no module of the projects: loading one loads nothing else."""
    out = set()
    for init in list((REPO / "dexvla").rglob("__init__.py")) + list((REPO / "dostwins").rglob("__init__.py")):
        imports = [n for n in ast.walk(parse_file(init)) if isinstance(n, (ast.Import, ast.ImportFrom))]
        if not any(isinstance(n, ast.ImportFrom) and (n.level or (n.module or "").startswith(("dexvla", "dostwins")))
                   or isinstance(n, ast.Import) and any(a.name.startswith(("dexvla", "dostwins")) for a in n.names)
                   for n in imports):
            out.add(".".join(init.relative_to(REPO).parent.parts))
    return out


@pytest.fixture(scope="module")
def loaded() -> dict[str, list[str]]:
    """module -> the project modules importing it loads (each in a process of its own)."""
    names = module_names("dexvla") + module_names("dostwins")
    extra = {m: list(v) for m, v in IN_PROCESS.items()}  # what their functions import when they run
    r = subprocess.run([sys.executable, str(HELPER), json.dumps(names), json.dumps(extra)], capture_output=True,
                       text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    results = json.loads(r.stdout.splitlines()[-1])
    errors = {n: res["error"] for n, res in results.items() if "error" in res}
    assert not errors, errors
    return {n: res["loaded"] for n, res in results.items()}


def test_dexvla_imports_downwards_only_and_never_dostwins(loaded):
    bare = bare_packages()
    problems = []
    for module, mods in loaded.items():
        if not within(module, "dexvla"):
            continue
        problems += [f"{module} loads {m}" for m in mods if within(m, "dostwins")]
        problems += [f"{module} (layer {layer(module)}) loads {m} (layer {layer(m)})" for m in mods
                     if within(m, "dexvla") and m not in bare and layer(m) > layer(module)]
    assert not problems, "\n".join(problems)


def test_nothing_below_the_exp_layer_loads_it(loaded):
    below = [m for m in loaded if within(m, "dexvla") and layer(m) < layer("dexvla.exp")]
    assert len(below) > 40
    assert [m for m in below if "dexvla.exp" in loaded[m]] == []


def test_the_training_loop_loads_no_policy(loaded):
    """The loop takes the trainer section and the loss weights: importing it loads no policy and no model (it took
    ~7 s when it went through dexvla.exp, which imports every policy)."""
    mods = loaded["dexvla.train.loop"]
    assert [m for m in mods if m in POLICY_MODULES or within(m, "dexvla.models")] == []
    assert "dexvla.config" in mods and "dexvla.policies.loss" in mods


def test_dostwins_takes_only_the_allowed_parts_of_dexvla(loaded):
    """By what importing each dostwins module loads, and by the import statements themselves, those inside
    functions included (which no import of the module runs: the callback's)."""
    bare = bare_packages()
    problems = []
    for module, mods in loaded.items():
        if not within(module, "dostwins"):
            continue
        for m in mods:
            if not within(m, "dexvla") or m in LEAVES or m in bare:
                continue
            if module in IN_PROCESS:
                ok = not any(within(m, p) for p in NOT_FOR_THE_CALLBACK)
            else:
                ok = any(within(m, p) for p in FOR_DOSTWINS)
            if not ok:
                problems.append(f"{module} loads {m}")
    for path in sorted((REPO / "dostwins").rglob("*.py")):
        module = ".".join(path.relative_to(REPO).with_suffix("").parts)
        allowed = FOR_DOSTWINS + IN_PROCESS.get(module, ())
        for node in ast.walk(parse_file(path)):
            targets = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            problems += [f"{path.relative_to(REPO)}:{node.lineno} imports {t}" for t in targets
                         if within(t, "dexvla") and not any(within(t, p) for p in allowed)]
    assert not problems, "\n".join(problems)
    for module, imports in IN_PROCESS.items():
        assert set(imports) <= set(loaded[module])


def test_the_torch_free_modules_load_no_torch():
    """A fresh interpreter importing every one of them: `dexvla serve --scripted` and `--mean-action` need no torch."""
    code = (f"import sys\nfor m in {TORCH_FREE!r}: __import__(m)\n"
            "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
