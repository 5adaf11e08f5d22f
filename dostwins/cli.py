"""The ``dostwins`` command."""

from __future__ import annotations

import argparse
import sys

from . import __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dostwins",
                                description="DOS-Twins: Real2Sim digital twins for evaluating robot policies.")
    p.add_argument("--version", action="version", version=f"dostwins {__version__}")
    return p


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    build_parser().print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
