"""Python source read as a syntax tree for the tests that check the code by its text (imports, definitions)."""

from __future__ import annotations

import ast
import gc
from pathlib import Path


def parse_file(path: Path) -> ast.Module:
    """``ast.parse`` of ``path`` with the garbage collector held off: a finalizer run in the middle of the tree's
    construction (a MuJoCo renderer's, late in a long test run) makes CPython 3.11.7 raise "SystemError: AST
    constructor recursion depth mismatch"."""
    text = Path(path).read_text(encoding="utf-8")
    was = gc.isenabled()
    gc.disable()
    try:
        return ast.parse(text, str(path))
    finally:
        if was:
            gc.enable()
