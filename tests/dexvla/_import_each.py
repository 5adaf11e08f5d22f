"""``python _import_each.py NAMES_JSON [EXTRA_JSON]``: import each module of NAMES in a process of its own and print,
as the last line of stdout, ``{name: {"loaded": [the dexvla/dostwins modules in its sys.modules]}}`` (or
``{"error": ...}``). EXTRA maps a name to more modules its process imports after it.

Each process is forked from this one, which has loaded no module of the projects: only the third-party packages
they use (found by a first child that imports every name), so that each child runs project code alone (about a
second each, instead of the five that torch + transformers take) and the modules it loads are exactly those its
import pulls in. Used by tests/dexvla/test_layers.py.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import json
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

PROJECTS = ("dexvla", "dostwins")
# torch leaves idle native threads behind at import; the children only import modules (no thread of theirs is
# waited on), so Python 3.12's warning about forking a multi-threaded process does not apply here
warnings.filterwarnings("ignore", message=r".*use of fork\(\) may lead to deadlocks", category=DeprecationWarning)


def ours(module: str) -> bool:
    return module.split(".")[0] in PROJECTS


def in_child(work: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``work()`` in a forked child; its JSON result (or the error it raised)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        os.close(r)
        try:
            result = work()
        except BaseException as e:  # noqa: BLE001 - reported, not raised: the parent goes on with the next module
            result = {"error": f"{type(e).__name__}: {e}"}
        with os.fdopen(w, "w") as f:
            json.dump(result, f)
        os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        text = f.read()
    os.waitpid(pid, 0)
    return json.loads(text or '{"error": "the process died"}')


def warm_up(names: list[str]) -> None:
    """Import here what the modules' own top-level import statements name of third-party packages (torch,
    transformers, mujoco...), so that the first child, forked after it, finds them loaded: only a speed-up (they are
    among the third-party modules that child reports, which this process imports after it anyway), which spares
    importing them twice, once in each process (~6 s)."""
    roots = {}  # found without importing them (find_spec of a submodule would import its package)
    for name in names:
        top, *rest = name.split(".")
        if top not in roots:
            spec = importlib.util.find_spec(top)
            roots[top] = Path(spec.origin).parent if spec and spec.origin else None
        if roots[top] is None:
            continue
        path = roots[top].joinpath(*rest)
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        if not path.is_file():
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.Import):
                wanted = [(a.name, []) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                wanted = [(node.module, [a.name for a in node.names])]
            else:
                continue
            for module, attrs in wanted:
                if ours(module) or module == "__future__":
                    continue
                try:
                    loaded = importlib.import_module(module)
                    for attr in attrs:
                        getattr(loaded, attr, None)  # transformers' lazy names load their modules
                except BaseException:  # noqa: BLE001 - a hint only: the first child imports it, or reports its error
                    pass
    assert not [m for m in sys.modules if ours(m)], "a third-party module imported the project"


def main() -> None:
    names = json.loads(sys.argv[1])
    extra = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}

    def everything() -> dict[str, Any]:
        for name in names + [m for ms in extra.values() for m in ms]:
            importlib.import_module(name)
        return {"third_party": [m for m in list(sys.modules) if not ours(m)]}

    warm_up(names)
    preload = in_child(everything)
    if "error" in preload:
        print(json.dumps({n: preload for n in names}))
        return
    for module in preload["third_party"]:
        try:
            importlib.import_module(module)
        except BaseException:  # noqa: BLE001 - one that imports only in its package's context: the child imports it so
            pass
    assert not [m for m in sys.modules if ours(m)], "a third-party module imported the project"

    def one(name: str) -> Callable[[], dict[str, Any]]:
        def work() -> dict[str, Any]:
            for module in [name, *extra.get(name, [])]:
                importlib.import_module(module)
            return {"loaded": sorted(m for m in sys.modules if ours(m))}
        return work

    print(json.dumps({name: in_child(one(name)) for name in names}))


if __name__ == "__main__":
    main()
