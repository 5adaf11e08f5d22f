"""(placeholder: being written)"""

from __future__ import annotations

import argparse


def add_excite(sub: argparse._SubParsersAction) -> None:
    pass


def add_controller(sub: argparse._SubParsersAction) -> None:
    pass
