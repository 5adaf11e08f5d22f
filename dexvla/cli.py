"""The ``dexvla`` command."""

from __future__ import annotations

import argparse
import os
import sys

from . import __version__
from .data import cli as data_cli
from .data.errors import DexdataError
from .serve import cli as serve_cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dexvla", description="dexvla: Vision-Language-Action toolbox.")
    p.add_argument("--version", action="version", version=f"dexvla {__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="GROUP", required=True)
    data_cli.add_parser(sub)
    serve_cli.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DexdataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as e:  # a bug, not bad input: say so in one line (DEXVLA_DEBUG=1 shows the traceback)
        if os.environ.get("DEXVLA_DEBUG"):
            raise
        print(f"error: unexpected {type(e).__name__}: {e} (a bug: please report it; DEXVLA_DEBUG=1 shows the "
              f"traceback)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
